//! Journal tests: sequence, caps, paging, and recovery from a crash mid-record.

use std::io::Write;

use seatrack_common::wire::{
    self, AckOutcome, CommandAck, JournalCountQuery, JournalQuery, JournalRecord, examples,
};

use super::*;

fn robot() -> RobotId {
    RobotId::new("sphere-01").unwrap()
}

fn ack(seq: u64) -> JournalRecord {
    JournalRecord::Ack(CommandAck {
        robot_id: robot(),
        seq,
        command_id: format!("c-{seq}"),
        acked_at_us: 1_000 + seq as i64,
        outcome: AckOutcome::Accepted,
    })
}

fn track(seq: u64) -> JournalRecord {
    let mut update: wire::TrackUpdate =
        wire::decode(examples::get("TrackUpdate").unwrap().as_bytes()).unwrap();
    update.seq = seq;
    update.frame_seq = seq;
    JournalRecord::Track(update)
}

/// 4 KiB segments, so a few dozen entries span several.
fn small_segments() -> JournalCaps {
    JournalCaps {
        segment_bytes: 4096,
        ..JournalCaps::default()
    }
}

fn append_n(journal: &mut Journal, n: u64) {
    for _ in 0..n {
        let seq = journal.next_seq();
        journal
            .append(
                seq as i64 * 1_000,
                if seq.is_multiple_of(2) {
                    ack(seq)
                } else {
                    track(seq)
                },
            )
            .unwrap();
    }
}

fn seqs(page: &JournalPage) -> Vec<u64> {
    page.entries.iter().map(|e| e.seq).collect()
}

#[test]
fn sequence_numbers_continue_across_reopen() {
    let dir = tempfile::tempdir().unwrap();
    let mut journal = Journal::open(dir.path(), JournalCaps::default()).unwrap();
    assert_eq!(journal.next_seq(), 1);
    append_n(&mut journal, 5);
    journal.sync().unwrap();
    drop(journal);

    let mut journal = Journal::open(dir.path(), JournalCaps::default()).unwrap();
    assert_eq!(
        journal.recovery(),
        Recovery {
            truncated_bytes: 0,
            records: 5
        }
    );
    assert_eq!(journal.next_seq(), 6);
    append_n(&mut journal, 2);
    let page = journal
        .page(
            &robot(),
            JournalQuery {
                since: 0,
                limit: 100,
            },
        )
        .unwrap();
    assert_eq!(seqs(&page), (1..=7).collect::<Vec<_>>());
    assert_eq!(page.entries[1].record, ack(2));
}

#[test]
fn a_segment_named_outside_the_sequence_range_is_refused_by_name() {
    let dir = tempfile::tempdir().unwrap();
    let mut journal = Journal::open(dir.path(), JournalCaps::default()).unwrap();
    append_n(&mut journal, 5);
    journal.sync().unwrap();
    drop(journal);
    // 0 once underflowed `first_seq - 1`, and u64::MAX overflowed `last_seq + 1`.
    for name in ["00000000000000000000.seg", "18446744073709551615.seg"] {
        let stray = dir.path().join(name);
        std::fs::write(&stray, b"").unwrap();
        let error = Journal::open(dir.path(), JournalCaps::default()).unwrap_err();
        assert!(matches!(error, JournalError::SegmentName { .. }), "{error}");
        assert!(error.to_string().contains(name), "{error}");
        std::fs::remove_file(&stray).unwrap();
        // The journal's own segments are untouched.
        let journal = Journal::open(dir.path(), JournalCaps::default()).unwrap();
        assert_eq!(journal.next_seq(), 6);
    }
}

#[test]
fn a_record_out_of_sequence_is_refused() {
    let dir = tempfile::tempdir().unwrap();
    let mut journal = Journal::open(dir.path(), JournalCaps::default()).unwrap();
    let error = journal.append(0, ack(7)).unwrap_err();
    assert!(
        matches!(
            error,
            JournalError::OutOfSequence {
                seq: 7,
                expected: 1
            }
        ),
        "{error}"
    );
    assert_eq!(journal.next_seq(), 1, "nothing was written");
}

#[test]
fn pages_return_exactly_the_missing_range() {
    let dir = tempfile::tempdir().unwrap();
    let caps = small_segments();
    let mut journal = Journal::open(dir.path(), caps).unwrap();
    append_n(&mut journal, 40);
    assert!(
        journal.segments.len() > 3,
        "small segments roll: {}",
        journal.segments.len()
    );

    let page = journal
        .page(
            &robot(),
            JournalQuery {
                since: 17,
                limit: 10,
            },
        )
        .unwrap();
    assert_eq!(seqs(&page), (17..27).collect::<Vec<_>>());
    assert_eq!(page.next_since, Some(27));
    let rest = journal
        .page(
            &robot(),
            JournalQuery {
                since: 27,
                limit: 100,
            },
        )
        .unwrap();
    assert_eq!(seqs(&rest), (27..=40).collect::<Vec<_>>());
    assert_eq!(rest.next_since, None);
    let beyond = journal
        .page(
            &robot(),
            JournalQuery {
                since: 41,
                limit: 100,
            },
        )
        .unwrap();
    assert!(beyond.entries.is_empty());
}

#[test]
fn size_cap_drops_oldest_segments_and_counts_them() {
    let dir = tempfile::tempdir().unwrap();
    let caps = JournalCaps {
        max_bytes: 16 * 1024,
        ..small_segments()
    };
    let mut journal = Journal::open(dir.path(), caps).unwrap();
    append_n(&mut journal, 200);
    assert!(
        journal.bytes() <= 16 * 1024 + 4096 + 2048,
        "journal is {} bytes",
        journal.bytes()
    );
    let first = journal.first_available_seq();
    assert!(first > 1);
    assert_eq!(journal.dropped(), first - 1);
    let page = journal
        .page(
            &robot(),
            JournalQuery {
                since: 0,
                limit: 10_000,
            },
        )
        .unwrap();
    assert_eq!(page.first_available_seq, first);
    assert_eq!(page.dropped, first - 1);
    assert_eq!(
        seqs(&page),
        (first..=200).collect::<Vec<_>>(),
        "what is kept is contiguous"
    );
}

#[test]
fn age_cap_drops_segments_older_than_it() {
    let dir = tempfile::tempdir().unwrap();
    let caps = JournalCaps {
        segment_bytes: 2048,
        max_age: Duration::from_millis(10),
        ..JournalCaps::default()
    };
    let mut journal = Journal::open(dir.path(), caps).unwrap();
    append_n(&mut journal, 30); // recorded_at_us = seq ms: the early segments age out
    assert!(journal.first_available_seq() > 1);
    let newest = journal
        .page(
            &robot(),
            JournalQuery {
                since: 0,
                limit: 10_000,
            },
        )
        .unwrap();
    assert_eq!(newest.entries.last().unwrap().seq, 30);
}

#[test]
fn a_crash_mid_record_is_recovered_up_to_the_last_whole_record() {
    for cut in [1usize, 4, 8, 20] {
        let dir = tempfile::tempdir().unwrap();
        let mut journal = Journal::open(dir.path(), JournalCaps::default()).unwrap();
        append_n(&mut journal, 10);
        let path = journal.newest_segment_path().unwrap();
        drop(journal);
        // The crash: the 11th record's write stopped `cut` bytes in.
        let mut partial = Vec::new();
        let payload = serde_json::to_vec(&JournalEntry {
            seq: 11,
            recorded_at_us: 11_000,
            record: ack(11),
        })
        .unwrap();
        partial.extend_from_slice(&(payload.len() as u32).to_le_bytes());
        partial.extend_from_slice(&crc32fast::hash(&payload).to_le_bytes());
        partial.extend_from_slice(&payload);
        partial.truncate(cut);
        std::fs::OpenOptions::new()
            .append(true)
            .open(&path)
            .unwrap()
            .write_all(&partial)
            .unwrap();

        let mut journal = Journal::open(dir.path(), JournalCaps::default()).unwrap();
        assert_eq!(
            journal.recovery(),
            Recovery {
                truncated_bytes: cut as u64,
                records: 10
            },
            "cut at {cut}"
        );
        assert_eq!(journal.next_seq(), 11);
        append_n(&mut journal, 1);
        drop(journal);
        let journal = Journal::open(dir.path(), JournalCaps::default()).unwrap();
        let page = journal
            .page(
                &robot(),
                JournalQuery {
                    since: 0,
                    limit: 100,
                },
            )
            .unwrap();
        assert_eq!(seqs(&page), (1..=11).collect::<Vec<_>>(), "cut at {cut}");
    }
}

#[test]
fn corrupt_bytes_at_the_end_are_cut_not_trusted() {
    let dir = tempfile::tempdir().unwrap();
    let mut journal = Journal::open(dir.path(), JournalCaps::default()).unwrap();
    append_n(&mut journal, 3);
    let path = journal.newest_segment_path().unwrap();
    drop(journal);
    // Flip a byte inside the last record's payload: its CRC no longer matches.
    let mut bytes = std::fs::read(&path).unwrap();
    let last = bytes.len() - 5;
    bytes[last] ^= 0x55;
    std::fs::write(&path, &bytes).unwrap();

    let journal = Journal::open(dir.path(), JournalCaps::default()).unwrap();
    assert_eq!(journal.next_seq(), 3);
    assert!(journal.recovery().truncated_bytes > 0);
}

#[test]
fn pages_stay_under_the_wire_message_cap() {
    let dir = tempfile::tempdir().unwrap();
    let mut journal = Journal::open(dir.path(), JournalCaps::default()).unwrap();
    // Track updates with many tracks: ~30 kB each, so 10 000 would be far over 1 MiB.
    for _ in 0..100 {
        let seq = journal.next_seq();
        let JournalRecord::Track(mut update) = track(seq) else {
            unreachable!()
        };
        let one = update.tracks[0].clone();
        update.tracks = vec![one; 100];
        journal.append(0, JournalRecord::Track(update)).unwrap();
    }
    let page = journal
        .page(
            &robot(),
            JournalQuery {
                since: 1,
                limit: 10_000,
            },
        )
        .unwrap();
    let encoded = wire::encode(&page);
    assert!(
        encoded.len() < wire::MAX_JSON_BYTES,
        "page is {} bytes",
        encoded.len()
    );
    assert!(
        page.entries.len() > 1 && page.entries.len() < 100,
        "{} entries",
        page.entries.len()
    );
    let next = page.next_since.expect("the page was cut by size");
    assert_eq!(next, page.entries.last().unwrap().seq + 1);
    let rest = journal
        .page(
            &robot(),
            JournalQuery {
                since: next,
                limit: 10_000,
            },
        )
        .unwrap();
    assert_eq!(
        rest.entries.first().unwrap().seq,
        next,
        "nothing skipped at the cut"
    );
}

#[test]
fn entries_since_reads_every_page_to_the_end() {
    let dir = tempfile::tempdir().unwrap();
    let mut journal = Journal::open(dir.path(), JournalCaps::default()).unwrap();
    // More entries than one page holds (MAX_LIMIT), so the iterator must page on.
    let total = u64::from(JournalQuery::MAX_LIMIT) + 250;
    append_n(&mut journal, total);
    let first_page = journal
        .page(
            &robot(),
            JournalQuery {
                since: 1,
                limit: JournalQuery::MAX_LIMIT,
            },
        )
        .unwrap();
    assert!(
        first_page.next_since.is_some(),
        "the journal spans more than one page"
    );
    for since in [0, 1, 7, total - 3, total + 1] {
        let seqs: Vec<u64> = journal
            .entries_since(&robot(), since)
            .map(|entry| entry.unwrap().seq)
            .collect();
        let expected: Vec<u64> = (since.max(1)..=total).collect();
        assert_eq!(seqs, expected, "since {since}");
    }
}

#[test]
fn count_tells_tracks_and_acks_of_a_range_apart() {
    let dir = tempfile::tempdir().unwrap();
    let caps = small_segments();
    let mut journal = Journal::open(dir.path(), caps).unwrap();
    // Odd seqs are tracks, even ones acks; then a status and a command, counted as
    // neither.
    append_n(&mut journal, 40);
    let mut status: wire::RobotStatus =
        wire::decode(examples::get("RobotStatus").unwrap().as_bytes()).unwrap();
    status.seq = 41;
    journal
        .append(41_000, JournalRecord::Status(status))
        .unwrap();
    let command: wire::Command =
        wire::decode(examples::get("Command:stop").unwrap().as_bytes()).unwrap();
    journal
        .append(42_000, JournalRecord::Command(command))
        .unwrap();
    assert!(journal.segments.len() > 3, "the ranges span segments");

    // (since, until, tracks, acks, until reported)
    let cases = [
        (1, Some(41), 20, 20, 41),
        (0, None, 20, 20, 43),
        (17, Some(27), 5, 5, 27),
        (17, Some(18), 1, 0, 18),
        (18, Some(19), 0, 1, 19),
        (39, Some(100), 1, 1, 100),
        (41, None, 0, 0, 43),
        (43, Some(50), 0, 0, 50),
    ];
    for (since, until, tracks, acks, until_reported) in cases {
        let count = journal
            .count(&robot(), JournalCountQuery { since, until })
            .unwrap();
        assert_eq!(
            (count.tracks, count.acks, count.since, count.until),
            (tracks, acks, since, until_reported),
            "[{since}, {until:?})"
        );
        assert_eq!((count.first_available_seq, count.dropped), (1, 0));
        assert_eq!(count.robot_id, robot());
    }
}

#[test]
fn count_reports_what_the_caps_dropped() {
    let dir = tempfile::tempdir().unwrap();
    let caps = JournalCaps {
        max_bytes: 16 * 1024,
        ..small_segments()
    };
    let mut journal = Journal::open(dir.path(), caps).unwrap();
    append_n(&mut journal, 200);
    let first = journal.first_available_seq();
    assert!(first > 1);
    let count = journal
        .count(
            &robot(),
            JournalCountQuery {
                since: 1,
                until: Some(201),
            },
        )
        .unwrap();
    assert_eq!(count.first_available_seq, first);
    assert_eq!(count.dropped, first - 1);
    // Only what is still held is counted.
    assert_eq!(count.tracks + count.acks, 201 - first);
    let odd = (first..=200).filter(|seq| seq % 2 == 1).count() as u64;
    assert_eq!((count.tracks, count.acks), (odd, 201 - first - odd));
}

/// A small tmpfs of its own, unmounted when dropped.
struct SmallDisk {
    dir: tempfile::TempDir,
}

impl SmallDisk {
    fn mount(bytes: u64) -> SmallDisk {
        let dir = tempfile::tempdir().unwrap();
        let status = std::process::Command::new("mount")
            .args(["-t", "tmpfs", "-o", &format!("size={bytes}"), "tmpfs"])
            .arg(dir.path())
            .status()
            .expect("mount runs");
        assert!(status.success(), "mount -t tmpfs failed (not root?)");
        SmallDisk { dir }
    }

    fn path(&self) -> &Path {
        self.dir.path()
    }
}

impl Drop for SmallDisk {
    fn drop(&mut self) {
        let _ = std::process::Command::new("umount")
            .arg(self.dir.path())
            .status();
    }
}

/// A full disk: appends fail, part-way through a record at least once, and once
/// space is freed the journal goes on from its last whole record, every entry
/// readable after a reopen. Before, the part of a record a failed write left stayed
/// in the segment, the next records followed it, and the next open ended the
/// segment there, losing every record after it.
#[test]
#[ignore = "needs root: mounts a small tmpfs"]
fn a_full_disk_loses_only_the_records_it_refused() {
    let disk = SmallDisk::mount(256 << 10);
    // Most of the disk is taken by something else, freed later.
    let filler = disk.path().join("filler");
    std::fs::write(&filler, vec![0u8; 200 << 10]).unwrap();
    let dir = disk.path().join("journal");
    // One segment (the default caps' are MiBs): records cross the disk's pages, so a
    // write can stop part-way through one.
    let mut journal = Journal::open(&dir, JournalCaps::default()).unwrap();
    let mut refused = 0;
    let mut written = 0u64;
    for _ in 0..2000 {
        let seq = journal.next_seq();
        match journal.append(seq as i64 * 1_000, track(seq)) {
            Ok(_) => written += 1,
            Err(JournalError::Io { .. }) => refused += 1,
            Err(other) => panic!("{other}"),
        }
        if refused >= 20 {
            break;
        }
    }
    assert!(
        refused >= 20 && written > 0,
        "written {written}, refused {refused}"
    );
    std::fs::remove_file(&filler).unwrap();
    for _ in 0..10 {
        let seq = journal.next_seq();
        journal.append(seq as i64 * 1_000, track(seq)).unwrap();
        written += 1;
    }
    drop(journal);
    let journal = Journal::open(&dir, JournalCaps::default()).unwrap();
    assert_eq!(
        journal.recovery().truncated_bytes,
        0,
        "a partial record was left"
    );
    let entries: Vec<u64> = journal
        .entries_since(&robot(), 0)
        .map(|entry| entry.unwrap().seq)
        .collect();
    assert_eq!(entries, (1..=written).collect::<Vec<_>>());
}
