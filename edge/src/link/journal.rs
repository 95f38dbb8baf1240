//! The edge's journal: every track update, status change, command and ack, appended
//! to disk so the shore can backfill whatever it missed.
//!
//! Layout: a directory of segment files named by their first sequence number
//! (`00000000000000000001.seg`). Each record is `len: u32 LE`, `crc32: u32 LE` (of the
//! payload, IEEE), then `len` bytes of the `JournalEntry` JSON. Segments roll at a
//! size cap; whole segments are dropped oldest first when the total size or the age
//! cap is exceeded.
//!
//! Crash safety: a crash can leave the newest segment ending in a partial record. On
//! open, every segment is scanned and the newest one is truncated after its last whole
//! record whose CRC matches; nothing before that point is lost. Sequence numbers are
//! contiguous from 1 across restarts, so `dropped = first_available_seq - 1`.
//!
//! Sharing: [`Journal`] is one owner's. The edge's tasks share it as a
//! [`SharedJournal`] (`shared`): appends take its lock only for the write into the
//! page cache; reads (pages, counts) take a [`JournalSnapshot`] of the segment list
//! under the lock and read the files without it; fsync runs on its own thread with
//! duplicated file handles. So neither a backfill's page reads nor an fsync ever
//! holds up publishing.

use std::fs::{self, File, OpenOptions};
use std::io::{self, BufReader, Read, Write};
use std::path::{Path, PathBuf};
use std::time::Duration;

use seatrack_common::keys::RobotId;
use seatrack_common::wire::{
    JournalCount, JournalCountQuery, JournalEntry, JournalPage, JournalQuery, JournalRecord,
};

mod shared;
pub use shared::{JournalSyncer, SharedJournal};

const HEADER_BYTES: u64 = 8;
/// Largest record accepted, in bytes (a `TrackUpdate` is a few kB).
pub const MAX_RECORD_BYTES: u32 = 1 << 20;

/// Most bytes of records one page carries, so that its JSON stays well under the
/// wire's 1 MiB message cap whatever `limit` says.
pub const MAX_PAGE_BYTES: u64 = 768 << 10;

/// Default caps.
pub const DEFAULT_SEGMENT_BYTES: u64 = 4 << 20;
pub const DEFAULT_MAX_BYTES: u64 = 256 << 20;
pub const DEFAULT_MAX_AGE: Duration = Duration::from_secs(7 * 24 * 3600);

/// Size and age caps of a journal.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct JournalCaps {
    /// A segment is closed and a new one started past this size.
    pub segment_bytes: u64,
    /// Oldest segments are dropped while the journal is larger than this.
    pub max_bytes: u64,
    /// Segments whose newest record is older than this are dropped.
    pub max_age: Duration,
}

impl Default for JournalCaps {
    fn default() -> Self {
        JournalCaps {
            segment_bytes: DEFAULT_SEGMENT_BYTES,
            max_bytes: DEFAULT_MAX_BYTES,
            max_age: DEFAULT_MAX_AGE,
        }
    }
}

#[derive(Debug, thiserror::Error)]
pub enum JournalError {
    #[error("journal {path}: {source}")]
    Io { path: PathBuf, source: io::Error },
    #[error("journal record is {len} bytes, at most {MAX_RECORD_BYTES} are allowed")]
    RecordTooLarge { len: usize },
    #[error("journal entry seq {seq} is not the next sequence number {expected}")]
    OutOfSequence { seq: u64, expected: u64 },
    #[error("cannot start the journal's sync thread: {0}")]
    SyncThread(io::Error),
    /// A segment file whose name is a sequence number no journal writes (0, or past
    /// the fleet log's 63 bits): not this journal's, or damaged. Left for the
    /// operator to move away, rather than guessed at.
    #[error(
        "journal {path}: a segment's first sequence number must be 1 to {MAX_SEQ}; move the file out of the journal directory"
    )]
    SegmentName { path: PathBuf },
}

/// The largest sequence number a journal holds: the fleet log stores them as
/// signed 64-bit integers.
pub const MAX_SEQ: u64 = i64::MAX as u64;

impl JournalError {
    /// A segment file that was listed is gone: the caps dropped it while a reader
    /// without the writer's lock was on its way to it.
    fn is_vanished_segment(&self) -> bool {
        matches!(self, JournalError::Io { source, .. } if source.kind() == io::ErrorKind::NotFound)
    }
}

/// One segment file and the range of sequence numbers it holds.
#[derive(Debug, Clone)]
struct Segment {
    path: PathBuf,
    first_seq: u64,
    /// `first_seq - 1` while empty.
    last_seq: u64,
    bytes: u64,
    newest_recorded_at_us: i64,
}

/// What opening a journal found.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct Recovery {
    /// Bytes cut from the end of the newest segment (a partial or corrupt record).
    pub truncated_bytes: u64,
    /// Whole records read back.
    pub records: u64,
}

/// An open journal, one owner's: the edge shares it as a [`SharedJournal`].
#[derive(Debug)]
pub struct Journal {
    dir: PathBuf,
    caps: JournalCaps,
    segments: Vec<Segment>,
    /// The newest segment, open for appending.
    writer: Option<File>,
    /// Segments rolled over since the last sync, still to be forced to disk.
    rolled: Vec<(PathBuf, File)>,
    recovery: Recovery,
}

/// The segment list of a journal at one instant: enough to read every entry written
/// before it from the files, without the writer (appends only add after its end; a
/// segment the caps drop meanwhile is either still open here or gone, see
/// [`SharedJournal::page`]).
#[derive(Debug, Clone)]
pub struct JournalSnapshot {
    segments: Vec<Segment>,
}

/// The files of a journal to force to disk, taken from it so the fsync itself runs
/// without it (duplicated handles: syncing one syncs the file).
#[derive(Debug)]
pub struct PendingSync {
    files: Vec<(PathBuf, File)>,
}

impl PendingSync {
    /// Forces the files' written data to stable storage (blocking).
    pub fn run(self) -> Result<(), JournalError> {
        for (path, file) in &self.files {
            file.sync_data().map_err(io_error(path))?;
        }
        Ok(())
    }
}

fn io_error(path: &Path) -> impl FnOnce(io::Error) -> JournalError + '_ {
    move |source| JournalError::Io {
        path: path.to_owned(),
        source,
    }
}

fn segment_name(first_seq: u64) -> String {
    format!("{first_seq:020}.seg")
}

impl Journal {
    /// Opens (or creates) the journal in `dir`, recovering from a crash mid-write.
    pub fn open(dir: impl Into<PathBuf>, caps: JournalCaps) -> Result<Journal, JournalError> {
        let dir = dir.into();
        fs::create_dir_all(&dir).map_err(io_error(&dir))?;
        let mut firsts: Vec<u64> = Vec::new();
        for entry in fs::read_dir(&dir).map_err(io_error(&dir))? {
            let entry = entry.map_err(io_error(&dir))?;
            let name = entry.file_name();
            let Some(first) = name
                .to_str()
                .and_then(|n| n.strip_suffix(".seg"))
                .and_then(|n| n.parse::<u64>().ok())
            else {
                continue;
            };
            if !(1..=MAX_SEQ).contains(&first) {
                return Err(JournalError::SegmentName {
                    path: dir.join(name),
                });
            }
            firsts.push(first);
        }
        firsts.sort_unstable();

        let mut recovery = Recovery::default();
        let mut segments = Vec::with_capacity(firsts.len());
        let count = firsts.len();
        for (index, first_seq) in firsts.into_iter().enumerate() {
            let path = dir.join(segment_name(first_seq));
            let scan = scan_segment(&path, first_seq)?;
            recovery.records += scan.records;
            let is_newest = index + 1 == count;
            if scan.good_bytes < scan.file_bytes && is_newest {
                let file = OpenOptions::new()
                    .write(true)
                    .open(&path)
                    .map_err(io_error(&path))?;
                file.set_len(scan.good_bytes).map_err(io_error(&path))?;
                file.sync_all().map_err(io_error(&path))?;
                recovery.truncated_bytes = scan.file_bytes - scan.good_bytes;
                tracing::warn!(path = %path.display(), truncated_bytes = recovery.truncated_bytes, "journal recovered after an interrupted write");
            }
            segments.push(Segment {
                path,
                first_seq,
                last_seq: first_seq - 1 + scan.records,
                bytes: scan.good_bytes,
                newest_recorded_at_us: scan.newest_recorded_at_us,
            });
        }
        Ok(Journal {
            dir,
            caps,
            segments,
            writer: None,
            rolled: Vec::new(),
            recovery,
        })
    }

    /// What [`Journal::open`] found and repaired.
    pub fn recovery(&self) -> Recovery {
        self.recovery
    }

    /// The sequence number the next entry must carry.
    pub fn next_seq(&self) -> u64 {
        next_seq(&self.segments)
    }

    /// Oldest sequence number still held (`next_seq` when empty).
    pub fn first_available_seq(&self) -> u64 {
        first_available_seq(&self.segments)
    }

    /// Entries dropped by the caps since the journal was created.
    pub fn dropped(&self) -> u64 {
        self.first_available_seq() - 1
    }

    /// The segment list as it is now, to read from without this journal.
    pub fn snapshot(&self) -> JournalSnapshot {
        JournalSnapshot {
            segments: self.segments.clone(),
        }
    }

    /// Total bytes on disk.
    pub fn bytes(&self) -> u64 {
        self.segments.iter().map(|s| s.bytes).sum()
    }

    /// Appends `record` as the next entry and returns its sequence number. `record`'s
    /// own `seq` field (where it has one) must already equal [`Journal::next_seq`].
    pub fn append(
        &mut self,
        recorded_at_us: i64,
        record: JournalRecord,
    ) -> Result<u64, JournalError> {
        let seq = self.next_seq();
        let entry = JournalEntry {
            seq,
            recorded_at_us,
            record,
        };
        if let Some(record_seq) = record_seq(&entry.record)
            && record_seq != seq
        {
            return Err(JournalError::OutOfSequence {
                seq: record_seq,
                expected: seq,
            });
        }
        let payload = serde_json::to_vec(&entry).expect("journal entries always serialise");
        let len = u32::try_from(payload.len())
            .ok()
            .filter(|len| *len <= MAX_RECORD_BYTES)
            .ok_or(JournalError::RecordTooLarge { len: payload.len() })?;
        let needs_new_segment = self
            .segments
            .last()
            .is_none_or(|s| s.bytes >= self.caps.segment_bytes);
        if needs_new_segment {
            if let (Some(file), Some(segment)) = (self.writer.take(), self.segments.last()) {
                self.rolled.push((segment.path.clone(), file));
            }
            let path = self.dir.join(segment_name(seq));
            self.segments.push(Segment {
                path,
                first_seq: seq,
                last_seq: seq - 1,
                bytes: 0,
                newest_recorded_at_us: recorded_at_us,
            });
        }
        let segment = self
            .segments
            .last_mut()
            .expect("a segment was just ensured");
        if self.writer.is_none() {
            match OpenOptions::new()
                .create(true)
                .append(true)
                .open(&segment.path)
            {
                Ok(file) => self.writer = Some(file),
                Err(source) => {
                    let path = segment.path.clone();
                    // A segment this append began and could not create is not kept:
                    // the next append begins it again.
                    if needs_new_segment {
                        self.segments.pop();
                    }
                    return Err(JournalError::Io { path, source });
                }
            }
        }
        let writer = self.writer.as_mut().expect("writer was just opened");
        let mut record = Vec::with_capacity(HEADER_BYTES as usize + payload.len());
        record.extend_from_slice(&len.to_le_bytes());
        record.extend_from_slice(&crc32fast::hash(&payload).to_le_bytes());
        record.extend_from_slice(&payload);
        // One write call per record: a crash leaves at most one partial record at the end.
        if let Err(source) = writer.write_all(&record) {
            // A write that failed part-way (a full disk) left part of the record: cut
            // the file back to its whole records, so that the next append follows
            // one (a partial record in the middle would end the segment at the next
            // open, and every record after it with it).
            if let Err(error) = writer.set_len(segment.bytes) {
                tracing::warn!(path = %segment.path.display(), %error, "cannot cut a failed journal write back; the segment is reopened");
            }
            self.writer = None;
            return Err(JournalError::Io {
                path: segment.path.clone(),
                source,
            });
        }
        segment.bytes += record.len() as u64;
        segment.last_seq = seq;
        segment.newest_recorded_at_us = recorded_at_us;
        self.enforce_caps(recorded_at_us)?;
        Ok(seq)
    }

    /// Forces written entries to stable storage.
    pub fn sync(&mut self) -> Result<(), JournalError> {
        self.pending_sync()?.run()
    }

    /// What [`Journal::sync`] would force to disk, to be run without the journal:
    /// the segments rolled over since the last sync and a duplicate of the writer's
    /// handle. Cheap (no I/O but a `dup`).
    pub fn pending_sync(&mut self) -> Result<PendingSync, JournalError> {
        let mut files = std::mem::take(&mut self.rolled);
        if let (Some(writer), Some(segment)) = (self.writer.as_ref(), self.segments.last()) {
            let file = writer.try_clone().map_err(io_error(&segment.path))?;
            files.push((segment.path.clone(), file));
        }
        Ok(PendingSync { files })
    }

    fn enforce_caps(&mut self, now_us: i64) -> Result<(), JournalError> {
        let max_age_us = i64::try_from(self.caps.max_age.as_micros()).unwrap_or(i64::MAX);
        // Never drop the segment being written.
        while self.segments.len() > 1 {
            let oldest = &self.segments[0];
            let too_big = self.bytes() > self.caps.max_bytes;
            let too_old = now_us.saturating_sub(oldest.newest_recorded_at_us) > max_age_us;
            if !(too_big || too_old) {
                break;
            }
            let oldest = self.segments.remove(0);
            fs::remove_file(&oldest.path).map_err(io_error(&oldest.path))?;
            tracing::info!(
                first_seq = oldest.first_seq,
                last_seq = oldest.last_seq,
                too_big,
                too_old,
                "journal dropped its oldest segment"
            );
        }
        Ok(())
    }

    /// Entries with `seq >= query.since`, at most `query.limit` and at most
    /// [`MAX_PAGE_BYTES`] of them, as a wire page; `next_since` says where to go on.
    pub fn page(
        &self,
        robot_id: &RobotId,
        query: JournalQuery,
    ) -> Result<JournalPage, JournalError> {
        read_page(&self.segments, robot_id, query)
    }
}

impl Journal {
    /// How many track and ack entries are held in `[query.since, query.until)` (to
    /// the journal's end without `until`): read from disk like a page, but only the
    /// counts are returned.
    pub fn count(
        &self,
        robot_id: &RobotId,
        query: JournalCountQuery,
    ) -> Result<JournalCount, JournalError> {
        read_count(&self.segments, robot_id, query)
    }

    /// Every entry with `seq >= since`, oldest first, to the journal's end: the pages
    /// of [`Journal::page`] read one after the other (each at most
    /// [`JournalQuery::MAX_LIMIT`] entries and [`MAX_PAGE_BYTES`]), so a long journal is
    /// never all in memory. An error reading a page is the last item.
    pub fn entries_since(&self, robot_id: &RobotId, since: u64) -> EntriesSince<'_> {
        let robot_id = robot_id.clone();
        EntriesSince::new(since, move |query| self.page(&robot_id, query))
    }
}

impl JournalSnapshot {
    /// The sequence number the next entry took when the snapshot was made.
    pub fn next_seq(&self) -> u64 {
        next_seq(&self.segments)
    }

    /// Oldest sequence number held when the snapshot was made.
    pub fn first_available_seq(&self) -> u64 {
        first_available_seq(&self.segments)
    }

    /// [`Journal::page`] as of the snapshot.
    pub fn page(
        &self,
        robot_id: &RobotId,
        query: JournalQuery,
    ) -> Result<JournalPage, JournalError> {
        read_page(&self.segments, robot_id, query)
    }

    /// [`Journal::count`] as of the snapshot.
    pub fn count(
        &self,
        robot_id: &RobotId,
        query: JournalCountQuery,
    ) -> Result<JournalCount, JournalError> {
        read_count(&self.segments, robot_id, query)
    }
}

/// The iterator of [`Journal::entries_since`] and [`SharedJournal::entries_since`].
pub struct EntriesSince<'a> {
    read_page: Box<dyn FnMut(JournalQuery) -> Result<JournalPage, JournalError> + 'a>,
    /// Where the next page starts; `None` once the journal's end was read.
    next_since: Option<u64>,
    page: std::vec::IntoIter<JournalEntry>,
}

impl<'a> EntriesSince<'a> {
    fn new(
        since: u64,
        read_page: impl FnMut(JournalQuery) -> Result<JournalPage, JournalError> + 'a,
    ) -> Self {
        EntriesSince {
            read_page: Box::new(read_page),
            next_since: Some(since),
            page: Vec::new().into_iter(),
        }
    }
}

impl Iterator for EntriesSince<'_> {
    type Item = Result<JournalEntry, JournalError>;

    fn next(&mut self) -> Option<Self::Item> {
        loop {
            if let Some(entry) = self.page.next() {
                return Some(Ok(entry));
            }
            let since = self.next_since.take()?;
            let query = JournalQuery {
                since,
                limit: JournalQuery::MAX_LIMIT,
            };
            match (self.read_page)(query) {
                // A page cut before the end names where the next one starts; an empty
                // page is the end whatever it says.
                Ok(page) => {
                    self.next_since = page.next_since.filter(|_| !page.entries.is_empty());
                    self.page = page.entries.into_iter();
                }
                Err(error) => return Some(Err(error)),
            }
        }
    }
}

fn next_seq(segments: &[Segment]) -> u64 {
    segments.last().map_or(1, |s| s.last_seq + 1)
}

fn first_available_seq(segments: &[Segment]) -> u64 {
    segments
        .iter()
        .find(|s| s.last_seq >= s.first_seq)
        .map_or(next_seq(segments), |s| s.first_seq)
}

/// The page of `query` from `segments` (see [`Journal::page`]).
fn read_page(
    segments: &[Segment],
    robot_id: &RobotId,
    query: JournalQuery,
) -> Result<JournalPage, JournalError> {
    let limit = query.limit as usize;
    let mut entries = Vec::new();
    let mut bytes = 0u64;
    // Set when the page is cut (by count or size) before the journal's end.
    let mut cut_at: Option<u64> = None;
    for segment in segments
        .iter()
        .filter(|s| s.last_seq >= query.since.max(s.first_seq))
    {
        if cut_at.is_some() {
            break;
        }
        read_records(&segment.path, segment.bytes, |entry, _, record_bytes| {
            if entry.seq < query.since {
                return true;
            }
            let full = entries.len() >= limit
                || (!entries.is_empty() && bytes + record_bytes > MAX_PAGE_BYTES);
            if full {
                cut_at = Some(entry.seq);
                return false;
            }
            bytes += record_bytes;
            entries.push(entry);
            true
        })?;
    }
    let first_available_seq = first_available_seq(segments);
    Ok(JournalPage {
        robot_id: robot_id.clone(),
        entries,
        first_available_seq,
        dropped: first_available_seq - 1,
        next_since: cut_at,
    })
}

/// The count of `query` over `segments` (see [`Journal::count`]).
fn read_count(
    segments: &[Segment],
    robot_id: &RobotId,
    query: JournalCountQuery,
) -> Result<JournalCount, JournalError> {
    let until = query.until.unwrap_or_else(|| next_seq(segments));
    let first_available_seq = first_available_seq(segments);
    let mut count = JournalCount {
        robot_id: robot_id.clone(),
        since: query.since,
        until,
        tracks: 0,
        acks: 0,
        first_available_seq,
        dropped: first_available_seq - 1,
    };
    for segment in segments
        .iter()
        .filter(|s| s.last_seq >= query.since.max(s.first_seq) && s.first_seq < until)
    {
        read_records(&segment.path, segment.bytes, |entry, _, _| {
            if entry.seq >= until {
                return false;
            }
            if entry.seq >= query.since {
                match entry.record {
                    JournalRecord::Track(_) => count.tracks += 1,
                    JournalRecord::Ack(_) => count.acks += 1,
                    JournalRecord::Status(_) | JournalRecord::Command(_) => {}
                }
            }
            true
        })?;
    }
    Ok(count)
}

fn record_seq(record: &JournalRecord) -> Option<u64> {
    match record {
        JournalRecord::Track(update) => Some(update.seq),
        JournalRecord::Status(status) => Some(status.seq),
        JournalRecord::Ack(ack) => Some(ack.seq),
        JournalRecord::Command(_) => None,
    }
}

struct Scan {
    records: u64,
    good_bytes: u64,
    file_bytes: u64,
    newest_recorded_at_us: i64,
}

/// Reads whole, CRC-valid records from the start of a segment, stopping at the first
/// partial or corrupt one.
fn scan_segment(path: &Path, first_seq: u64) -> Result<Scan, JournalError> {
    let file_bytes = fs::metadata(path).map_err(io_error(path))?.len();
    let mut scan = Scan {
        records: 0,
        good_bytes: 0,
        file_bytes,
        newest_recorded_at_us: 0,
    };
    let mut expected = first_seq;
    read_records(path, file_bytes, |entry, end, _| {
        if entry.seq != expected {
            return false;
        }
        expected += 1;
        scan.records += 1;
        scan.good_bytes = end;
        scan.newest_recorded_at_us = entry.recorded_at_us;
        true
    })?;
    Ok(scan)
}

/// Calls `each(entry, end_offset, payload_bytes)` for every valid record up to `limit`
/// bytes until it returns false or a record is partial or corrupt; returns the offset
/// reached.
fn read_records(
    path: &Path,
    limit: u64,
    mut each: impl FnMut(JournalEntry, u64, u64) -> bool,
) -> Result<u64, JournalError> {
    let file = File::open(path).map_err(io_error(path))?;
    let mut reader = BufReader::with_capacity(64 * 1024, file.take(limit));
    let mut offset = 0u64;
    let mut payload = Vec::new();
    loop {
        let mut header = [0u8; HEADER_BYTES as usize];
        match reader.read_exact(&mut header) {
            Ok(()) => {}
            Err(e) if e.kind() == io::ErrorKind::UnexpectedEof => return Ok(offset),
            Err(e) => return Err(io_error(path)(e)),
        }
        let len = u32::from_le_bytes(header[..4].try_into().expect("4 bytes"));
        let crc = u32::from_le_bytes(header[4..].try_into().expect("4 bytes"));
        if len > MAX_RECORD_BYTES {
            return Ok(offset);
        }
        payload.resize(len as usize, 0);
        match reader.read_exact(&mut payload) {
            Ok(()) => {}
            Err(e) if e.kind() == io::ErrorKind::UnexpectedEof => return Ok(offset),
            Err(e) => return Err(io_error(path)(e)),
        }
        if crc32fast::hash(&payload) != crc {
            return Ok(offset);
        }
        let Ok(entry) = serde_json::from_slice::<JournalEntry>(&payload) else {
            return Ok(offset);
        };
        offset += HEADER_BYTES + u64::from(len);
        if !each(entry, offset, u64::from(len)) {
            return Ok(offset);
        }
    }
}

/// Used by tests to simulate a crash: the path of the segment being written.
#[cfg(test)]
impl Journal {
    fn newest_segment_path(&self) -> Option<PathBuf> {
        self.segments.last().map(|s| s.path.clone())
    }
}

#[cfg(test)]
mod tests;
