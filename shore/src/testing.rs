//! Test fixtures (feature `testing`): a throwaway PostgreSQL cluster and fresh
//! databases in it, so the fleet log's tests run against a real server; and
//! [`track_update`], the one sample `TrackUpdate` the shore's tests and benches share,
//! and [`process_cpu_seconds`] for the benches' CPU accounting.
//!
//! `SEATRACK_TEST_POSTGRES_URL` (a superuser URL such as
//! `postgres://postgres@127.0.0.1:5432`) points the tests at an existing server.
//! Otherwise the first test that asks starts one cluster per test process with
//! Debian's `initdb` and `postgres` (as the `postgres` user through `runuser` when
//! running as root, since PostgreSQL refuses to run as root) in a temporary
//! directory, listening only on a Unix socket in that directory (no TCP port to
//! probe for, which would race with anything else binding meanwhile), with fsync
//! off. A shell wrapper owns the
//! server and reads the test process's pipe: when the process exits, the pipe
//! closes, the wrapper stops the server and deletes the directory.

use std::path::{Path, PathBuf};
use std::process::{Child, ChildStdin, Command, Stdio};
use std::sync::{Mutex, OnceLock};
use std::time::Duration;

use seatrack_common::keys::RobotId;
use seatrack_common::wire::{
    BoxPx, ImageSize, StageTimings, Track, TrackState, TrackUpdate, VelocityPx,
};
use sqlx::Connection;

/// Serves `app` through the shore's accept loop ([`crate::http::serve`]) on a loopback
/// port the OS picks, in a task of its own: the address, and the task (abort it to
/// stop serving).
pub async fn serve_on_loopback(
    app: axum::Router,
    limits: crate::http::ServeLimits,
) -> std::io::Result<(
    std::net::SocketAddr,
    tokio::task::JoinHandle<std::io::Result<()>>,
)> {
    let listener = tokio::net::TcpListener::bind("127.0.0.1:0").await?;
    let address = listener.local_addr()?;
    let server = tokio::spawn(crate::http::serve(
        listener,
        app,
        limits,
        std::future::pending(),
    ));
    Ok((address, server))
}

/// Environment variable naming an existing server to test against.
pub const POSTGRES_URL_ENV: &str = "SEATRACK_TEST_POSTGRES_URL";

struct Cluster {
    // Kept open for the life of the test process: closing it stops the server.
    _wrapper: Mutex<(Child, ChildStdin)>,
}

static CLUSTER: OnceLock<Result<String, String>> = OnceLock::new();
static KEEP: OnceLock<Cluster> = OnceLock::new();

fn postgres_bin() -> Result<PathBuf, String> {
    let root = Path::new("/usr/lib/postgresql");
    let mut versions: Vec<PathBuf> = std::fs::read_dir(root)
        .map_err(|_| missing())?
        .filter_map(|entry| entry.ok().map(|e| e.path().join("bin")))
        .filter(|bin| bin.join("initdb").is_file() && bin.join("postgres").is_file())
        .collect();
    versions.sort();
    versions.pop().ok_or_else(missing)
}

fn missing() -> String {
    "PostgreSQL is not installed (no /usr/lib/postgresql/*/bin/initdb): run scripts/setup, which installs Debian's \
     postgresql, or set SEATRACK_TEST_POSTGRES_URL to a server's superuser URL"
        .to_owned()
}

fn is_root() -> bool {
    Command::new("id")
        .arg("-u")
        .output()
        .is_ok_and(|out| String::from_utf8_lossy(&out.stdout).trim() == "0")
}

/// The port in the socket's name (`.s.PGSQL.<port>`): no TCP port is bound.
const SOCKET_PORT: u16 = 5432;

/// The URL of database `name` on the server at `server` (a base URL, with the
/// socket directory as its `?host=` query for the fixture's own cluster).
fn database_url(server: &str, name: &str) -> String {
    match server.split_once('?') {
        Some((base, query)) => format!("{base}/{name}?{query}"),
        None => format!("{server}/{name}"),
    }
}

fn as_postgres(root: bool, program: &Path) -> Command {
    if root {
        let mut command = Command::new("runuser");
        command.args(["-u", "postgres", "--"]).arg(program);
        command
    } else {
        Command::new(program)
    }
}

fn start_cluster() -> Result<String, String> {
    if let Ok(url) = std::env::var(POSTGRES_URL_ENV) {
        return Ok(url.trim_end_matches('/').to_owned());
    }
    let bin = postgres_bin()?;
    let root = is_root();
    // As root the cluster runs as `postgres`, which must reach the directory: use
    // /tmp rather than a TMPDIR that may sit under /root.
    let base = if root {
        PathBuf::from("/tmp")
    } else {
        std::env::temp_dir()
    };
    let dir = base.join(format!(
        "seatrack-pg-{}-{}",
        std::process::id(),
        uuid::Uuid::new_v4().simple()
    ));
    std::fs::create_dir_all(&dir).map_err(|e| format!("cannot create {}: {e}", dir.display()))?;
    if root {
        let status = Command::new("chown")
            .arg("postgres:postgres")
            .arg(&dir)
            .status()
            .map_err(|e| e.to_string())?;
        if !status.success() {
            return Err(format!(
                "chown postgres {} failed (is Debian's postgresql installed? run scripts/setup)",
                dir.display()
            ));
        }
    }
    let data = dir.join("data");
    let initdb = as_postgres(root, &bin.join("initdb"))
        .arg("-D")
        .arg(&data)
        .args([
            "-U",
            "postgres",
            "--auth=trust",
            "-E",
            "UTF8",
            "--no-sync",
            "--no-instructions",
        ])
        .stdout(Stdio::null())
        .output()
        .map_err(|e| format!("cannot run initdb: {e}"))?;
    if !initdb.status.success() {
        return Err(format!(
            "initdb failed: {}",
            String::from_utf8_lossy(&initdb.stderr)
        ));
    }
    let port = SOCKET_PORT;
    let script = format!(
        "{postgres} -D {data} -p {port} -k {dir} -c listen_addresses= -c fsync=off -c synchronous_commit=off \
         -c full_page_writes=off -c max_connections=200 >{dir}/log 2>&1 & pid=$!; \
         read _; kill -INT $pid; wait $pid; rm -rf {dir}",
        postgres = bin.join("postgres").display(),
        data = data.display(),
        dir = dir.display(),
    );
    let mut command = if root {
        let mut command = Command::new("runuser");
        command.args(["-u", "postgres", "--", "sh", "-c", &script]);
        command
    } else {
        let mut command = Command::new("sh");
        command.args(["-c", &script]);
        command
    };
    let mut child = command
        .stdin(Stdio::piped())
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .spawn()
        .map_err(|e| format!("cannot start postgres: {e}"))?;
    let stdin = child
        .stdin
        .take()
        .ok_or("no stdin pipe to the postgres wrapper")?;
    let _ = KEEP.set(Cluster {
        _wrapper: Mutex::new((child, stdin)),
    });
    let socket = dir.join(format!(".s.PGSQL.{port}"));
    let deadline = std::time::Instant::now() + Duration::from_secs(30);
    while std::os::unix::net::UnixStream::connect(&socket).is_err() {
        if std::time::Instant::now() > deadline {
            let log = std::fs::read_to_string(dir.join("log")).unwrap_or_default();
            return Err(format!(
                "postgres did not listen on {} within 30 s: {log}",
                socket.display()
            ));
        }
        std::thread::sleep(Duration::from_millis(50));
    }
    Ok(format!(
        "postgres://postgres@localhost:{port}?host={}",
        dir.display()
    ))
}

/// The superuser URL of the test server (started on first use).
pub fn postgres_server() -> Result<String, String> {
    CLUSTER.get_or_init(start_cluster).clone()
}

/// A new, empty database on the test server; its URL. Panics with a message naming
/// `scripts/setup` when there is no PostgreSQL.
pub async fn fresh_postgres_database() -> String {
    let base = match tokio::task::spawn_blocking(postgres_server).await {
        Ok(Ok(base)) => base,
        Ok(Err(message)) => panic!("{message}"),
        Err(error) => panic!("postgres fixture: {error}"),
    };
    sqlx::any::install_default_drivers();
    let name = format!("seatrack_test_{}", uuid::Uuid::new_v4().simple());
    let deadline = tokio::time::Instant::now() + Duration::from_secs(30);
    loop {
        match sqlx::AnyConnection::connect(&database_url(&base, "postgres")).await {
            Ok(mut conn) => {
                let sql = format!("CREATE DATABASE {name}");
                sqlx::query(&sql)
                    .execute(&mut conn)
                    .await
                    .expect("create a test database");
                let _ = conn.close().await;
                return database_url(&base, &name);
            }
            // "the database system is starting up": retry until the deadline.
            Err(error) if tokio::time::Instant::now() < deadline => {
                let _ = error;
                tokio::time::sleep(Duration::from_millis(100)).await;
            }
            Err(error) => panic!("cannot connect to the test PostgreSQL at {base}: {error}"),
        }
    }
}

/// A `TrackUpdate` of `robot_id` with one confirmed candidate per id in `track_ids`,
/// captured at a fixed time plus 33 ms per `seq`.
pub fn track_update(robot_id: &RobotId, seq: u64, track_ids: &[u32]) -> TrackUpdate {
    let image = ImageSize {
        width_px: 640,
        height_px: 480,
    };
    let tracks = track_ids
        .iter()
        .map(|&track_id| {
            let bbox_in_image = BoxPx {
                x: 10.0 * track_id as f32,
                y: 20.0,
                width: 32.0,
                height: 24.0,
            };
            Track {
                track_id,
                class: "person".into(),
                confidence: 0.9,
                bbox_norm: bbox_in_image.to_norm(image),
                bbox_in_image,
                velocity: VelocityPx {
                    x_px_s: 1.5,
                    y_px_s: -0.5,
                },
                state: TrackState::Confirmed,
            }
        })
        .collect();
    TrackUpdate {
        robot_id: robot_id.clone(),
        seq,
        frame_seq: seq,
        captured_at_us: 1_765_536_000_000_000 + seq as i64 * 33_333,
        image,
        tracks,
        locked_track_id: None,
        timings: StageTimings {
            capture_us: 800,
            detect_us: None,
            track_us: 500,
            capture_to_publish_us: 1500,
        },
    }
}

/// CPU time (user + system) of process `pid` (a number, or `self`), seconds, from
/// `/proc/<pid>/stat` (100 Hz ticks); 0 when the process is gone.
pub fn process_cpu_seconds(pid: &str) -> f64 {
    let stat = std::fs::read_to_string(format!("/proc/{pid}/stat")).unwrap_or_default();
    let after = stat.rsplit_once(')').map(|(_, rest)| rest).unwrap_or("");
    let fields: Vec<&str> = after.split_whitespace().collect();
    let ticks = |i: usize| {
        fields
            .get(i)
            .and_then(|v| v.parse::<f64>().ok())
            .unwrap_or(0.0)
    };
    (ticks(11) + ticks(12)) / 100.0
}
