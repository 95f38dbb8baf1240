//! `seatrack fleet`: the fleet's keys. `init` makes a certificate authority and the
//! shore's identity; `enroll` gives a robot its own key pair and a certificate signed
//! by the CA whose common name is the robot id; `enroll-router` does the same for a
//! Zenoh router (`seatrack router`), which is not a robot; `revoke` retires a robot or
//! a router for good. The enrolled robots and routers are kept in lists in the shore's
//! identity (the authoritative copy) and in every router's, from which their Zenoh
//! access control is generated (`seatrack_common::session::AccessControl`).
//!
//! A fleet directory:
//!
//! ```text
//! D/ca.crt, D/ca.key          the CA (keep ca.key off the robots and the network)
//! D/shore/                    the shore's identity: ca.crt node.crt node.key robots.txt routers.txt
//! D/routers/<name>/           a router's identity, copied to its host: the same five files
//! D/robots/<robot_id>/        a robot's identity, copied to the Pi: ca.crt node.crt node.key
//! D/revoked.txt               names revoked (robots and routers), never enrolled again
//! ```
//!
//! Zenoh's TLS has no certificate revocation list (zenoh-link-tls 1.10 has no such
//! setting), and its access control matches a certificate by common name: revoking
//! takes the name out of every access control, and enrolment refuses the name for
//! ever, since a new certificate under it would re-admit the old one too.
//!
//! Robots and routers share the certificates' name space (a router's name may do
//! everything under `seatrack/**`), so a name is enrolled as one or the other, never
//! both. Keys are ECDSA P-256 (rcgen with ring), written with mode 0600.

use std::io::Write;
use std::os::unix::fs::OpenOptionsExt;
use std::path::{Path, PathBuf};
use std::time::{SystemTime, UNIX_EPOCH};

use rcgen::{
    BasicConstraints, CertificateParams, DistinguishedName, DnType, ExtendedKeyUsagePurpose, IsCa,
    Issuer, KeyPair, KeyUsagePurpose,
};
use seatrack_common::keys::RobotId;
use seatrack_common::session::{
    ENROLLED_ROBOTS_FILE, ENROLLED_ROUTERS_FILE, IDENTITY_CA_FILE, IDENTITY_CERTIFICATE_FILE,
    IDENTITY_KEY_FILE, SHORE_COMMON_NAME, parse_enrolled,
};

pub const CA_CERTIFICATE_FILE: &str = "ca.crt";
pub const CA_KEY_FILE: &str = "ca.key";
pub const SHORE_DIR: &str = "shore";
pub const ROBOTS_DIR: &str = "robots";
pub const ROUTERS_DIR: &str = "routers";
/// In the fleet directory: the revoked names, one a line.
pub const REVOKED_FILE: &str = "revoked.txt";
/// Names every shore and robot certificate carries, so loopback endpoints verify.
const LOOPBACK_NAMES: [&str; 3] = ["localhost", "127.0.0.1", "::1"];
/// Years a CA and a node certificate are valid for.
const CA_YEARS: i32 = 10;
const NODE_YEARS: i32 = 3;
const ROBOTS_HEADER: &str =
    "# robots enrolled in this fleet (seatrack fleet enroll), one id a line";
const ROUTERS_HEADER: &str =
    "# routers of this fleet (seatrack fleet enroll-router), one name a line";
const REVOKED_HEADER: &str =
    "# revoked robots and routers (seatrack fleet revoke): never enrolled again under this CA";

/// What a name is enrolled as.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum NodeKind {
    Robot,
    Router,
}

impl std::fmt::Display for NodeKind {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(match self {
            NodeKind::Robot => "robot",
            NodeKind::Router => "router",
        })
    }
}

/// Why a fleet command failed.
#[derive(Debug, thiserror::Error)]
pub enum FleetError {
    #[error("{0} already holds a fleet CA: refusing to overwrite it")]
    AlreadyInitialised(PathBuf),
    #[error("{0} holds no fleet CA: run `seatrack fleet init --dir {0}` first")]
    NotInitialised(PathBuf),
    #[error("{0} {1} is already enrolled (its identity is in {2})")]
    AlreadyEnrolled(NodeKind, RobotId, PathBuf),
    #[error(
        "{name} is already a {kind} of this fleet: robots and routers need distinct names, \
         since a certificate's common name decides what it may do"
    )]
    NameTaken { name: RobotId, kind: NodeKind },
    #[error(
        "{0} was revoked: zenoh matches certificates by common name, so enrolling {0} again \
         would admit the revoked certificate too; enroll under a new name, or re-create the \
         fleet's CA (`seatrack fleet init` in a new directory) and enroll every node again"
    )]
    Revoked(RobotId),
    #[error("{0} is neither a robot nor a router of this fleet")]
    NotEnrolled(RobotId),
    #[error("{SHORE_COMMON_NAME:?} is the shore's name and cannot be a robot's or a router's")]
    ReservedName,
    #[error("invalid certificate name {name:?}: {message}")]
    Name { name: String, message: String },
    #[error("cannot make a certificate: {0}")]
    Certificate(#[from] rcgen::Error),
    #[error("{path}: {source}")]
    Io {
        path: PathBuf,
        source: std::io::Error,
    },
    #[error("{path}: {message}")]
    Enrolled { path: PathBuf, message: String },
}

fn io(path: &Path) -> impl FnOnce(std::io::Error) -> FleetError + '_ {
    move |source| FleetError::Io {
        path: path.to_owned(),
        source,
    }
}

/// What `init` made.
#[derive(Debug, Clone)]
pub struct Initialised {
    pub ca_certificate: PathBuf,
    pub shore_identity: PathBuf,
}

/// Makes a fleet CA in `dir` and the shore's identity (common name
/// [`SHORE_COMMON_NAME`], valid for loopback and `shore_names`, host names or IP
/// addresses robots connect to).
pub fn init(dir: &Path, shore_names: &[String]) -> Result<Initialised, FleetError> {
    let ca_key_path = dir.join(CA_KEY_FILE);
    if ca_key_path.exists() {
        return Err(FleetError::AlreadyInitialised(dir.to_owned()));
    }
    std::fs::create_dir_all(dir).map_err(io(dir))?;
    let ca_key = KeyPair::generate()?;
    let ca_certificate = ca_params()?.self_signed(&ca_key)?;
    write_private(&ca_key_path, &ca_key.serialize_pem())?;
    let ca_certificate_path = dir.join(CA_CERTIFICATE_FILE);
    write_public(&ca_certificate_path, &ca_certificate.pem())?;
    let shore_identity = dir.join(SHORE_DIR);
    issue(dir, &shore_identity, SHORE_COMMON_NAME, shore_names)?;
    write_names(
        &shore_identity.join(ENROLLED_ROBOTS_FILE),
        ROBOTS_HEADER,
        &[],
    )?;
    write_names(
        &shore_identity.join(ENROLLED_ROUTERS_FILE),
        ROUTERS_HEADER,
        &[],
    )?;
    Ok(Initialised {
        ca_certificate: ca_certificate_path,
        shore_identity,
    })
}

/// Enrols `robot_id`: its identity directory under `dir/robots/`, ready to copy to
/// the robot, and its id added to the enrolled robots of the shore and of every
/// router. `names` are extra host names or addresses the robot's certificate is valid
/// for (when the shore connects to a listening robot).
pub fn enroll(dir: &Path, robot_id: &RobotId, names: &[String]) -> Result<PathBuf, FleetError> {
    check_new_name(dir, robot_id, NodeKind::Robot)?;
    let mut all_names = vec![robot_id.to_string()];
    all_names.extend(names.iter().cloned());
    let identity = dir.join(ROBOTS_DIR).join(robot_id.as_str());
    issue(dir, &identity, robot_id.as_str(), &all_names)?;
    let mut lists = Lists::read(dir)?;
    if !lists.robots.contains(robot_id) {
        lists.robots.push(robot_id.clone());
    }
    lists.write(dir)?;
    Ok(identity)
}

/// Enrols the router `name`: its identity directory under `dir/routers/` (certificate
/// with common name `name`, valid for loopback and `names`, the addresses robots and
/// other routers reach it by) with its own copy of the enrolled robots and routers,
/// and `name` added to the routers of the shore and of every other router.
pub fn enroll_router(dir: &Path, name: &RobotId, names: &[String]) -> Result<PathBuf, FleetError> {
    check_new_name(dir, name, NodeKind::Router)?;
    let identity = dir.join(ROUTERS_DIR).join(name.as_str());
    issue(dir, &identity, name.as_str(), names)?;
    let mut lists = Lists::read(dir)?;
    if !lists.routers.contains(name) {
        lists.routers.push(name.clone());
    }
    lists.write(dir)?;
    Ok(identity)
}

/// What [`revoke`] did.
#[derive(Debug, Clone)]
pub struct Revoked {
    pub kind: NodeKind,
    /// The private key copy it deleted, if the fleet directory held one.
    pub deleted_key: Option<PathBuf>,
    /// The identity directories whose lists no longer name it (the shore's first).
    pub updated: Vec<PathBuf>,
}

/// Revokes the robot or router `name`: out of the enrolled lists of the shore and of
/// every router, into the fleet's revoked list (enrolment refuses it from now on), and
/// its private key copy in the fleet directory deleted. The shore and the routers
/// enforce it once restarted with the new lists (zenoh's access control is fixed when
/// a session opens).
pub fn revoke(dir: &Path, name: &RobotId) -> Result<Revoked, FleetError> {
    if !is_initialised(dir) {
        return Err(FleetError::NotInitialised(dir.to_owned()));
    }
    let revoked_path = dir.join(REVOKED_FILE);
    let mut revoked = read_names(&revoked_path)?;
    if revoked.contains(name) {
        return Err(FleetError::Revoked(name.clone()));
    }
    let kind = enrolled_as(dir, name)?.ok_or_else(|| FleetError::NotEnrolled(name.clone()))?;
    let mut lists = Lists::read(dir)?;
    lists.robots.retain(|robot_id| robot_id != name);
    lists.routers.retain(|router| router != name);
    revoked.push(name.clone());
    write_names(&revoked_path, REVOKED_HEADER, &revoked)?;
    let updated = lists.write(dir)?;
    let key = dir
        .join(match kind {
            NodeKind::Robot => ROBOTS_DIR,
            NodeKind::Router => ROUTERS_DIR,
        })
        .join(name.as_str())
        .join(IDENTITY_KEY_FILE);
    let deleted_key = match std::fs::remove_file(&key) {
        Ok(()) => Some(key),
        Err(error) if error.kind() == std::io::ErrorKind::NotFound => None,
        Err(source) => return Err(FleetError::Io { path: key, source }),
    };
    Ok(Revoked {
        kind,
        deleted_key,
        updated,
    })
}

/// The robots enrolled in the shore identity directory `shore_identity` (an absent
/// list is an empty fleet).
pub fn enrolled(shore_identity: &Path) -> Result<Vec<RobotId>, FleetError> {
    read_names(&shore_identity.join(ENROLLED_ROBOTS_FILE))
}

/// The routers enrolled in the shore identity directory `shore_identity`.
pub fn enrolled_routers(shore_identity: &Path) -> Result<Vec<RobotId>, FleetError> {
    read_names(&shore_identity.join(ENROLLED_ROUTERS_FILE))
}

/// The names revoked in the fleet directory `dir`.
pub fn revoked(dir: &Path) -> Result<Vec<RobotId>, FleetError> {
    read_names(&dir.join(REVOKED_FILE))
}

/// Refuses `name` for a new `kind` enrolment: the shore's name, a revoked name, a name
/// enrolled as anything already.
fn check_new_name(dir: &Path, name: &RobotId, kind: NodeKind) -> Result<(), FleetError> {
    if name.as_str() == SHORE_COMMON_NAME {
        return Err(FleetError::ReservedName);
    }
    if !is_initialised(dir) {
        return Err(FleetError::NotInitialised(dir.to_owned()));
    }
    if revoked(dir)?.contains(name) {
        return Err(FleetError::Revoked(name.clone()));
    }
    match enrolled_as(dir, name)? {
        None => Ok(()),
        Some(existing) if existing == kind => {
            let identity = dir
                .join(match kind {
                    NodeKind::Robot => ROBOTS_DIR,
                    NodeKind::Router => ROUTERS_DIR,
                })
                .join(name.as_str());
            Err(FleetError::AlreadyEnrolled(kind, name.clone(), identity))
        }
        Some(existing) => Err(FleetError::NameTaken {
            name: name.clone(),
            kind: existing,
        }),
    }
}

/// What `name` is enrolled as: in the shore's lists, or with an identity directory.
fn enrolled_as(dir: &Path, name: &RobotId) -> Result<Option<NodeKind>, FleetError> {
    let lists = Lists::read(dir)?;
    let has_identity = |kind_dir: &str| {
        dir.join(kind_dir)
            .join(name.as_str())
            .join(IDENTITY_CERTIFICATE_FILE)
            .exists()
    };
    if lists.robots.contains(name) || has_identity(ROBOTS_DIR) {
        Ok(Some(NodeKind::Robot))
    } else if lists.routers.contains(name) || has_identity(ROUTERS_DIR) {
        Ok(Some(NodeKind::Router))
    } else {
        Ok(None)
    }
}

/// The enrolled robots and routers, as the shore's identity holds them.
struct Lists {
    robots: Vec<RobotId>,
    routers: Vec<RobotId>,
}

impl Lists {
    fn read(dir: &Path) -> Result<Lists, FleetError> {
        let shore = dir.join(SHORE_DIR);
        Ok(Lists {
            robots: enrolled(&shore)?,
            routers: enrolled_routers(&shore)?,
        })
    }

    /// Writes both lists to the shore's identity and every router's; returns the
    /// identity directories written.
    fn write(&self, dir: &Path) -> Result<Vec<PathBuf>, FleetError> {
        let mut identities = vec![dir.join(SHORE_DIR)];
        let routers = dir.join(ROUTERS_DIR);
        match std::fs::read_dir(&routers) {
            Ok(entries) => {
                let mut found = Vec::new();
                for entry in entries {
                    let path = entry.map_err(io(&routers))?.path();
                    if path.join(IDENTITY_CERTIFICATE_FILE).is_file() {
                        found.push(path);
                    }
                }
                found.sort();
                identities.extend(found);
            }
            Err(error) if error.kind() == std::io::ErrorKind::NotFound => {}
            Err(source) => {
                return Err(FleetError::Io {
                    path: routers,
                    source,
                });
            }
        }
        for identity in &identities {
            write_names(
                &identity.join(ENROLLED_ROBOTS_FILE),
                ROBOTS_HEADER,
                &self.robots,
            )?;
            write_names(
                &identity.join(ENROLLED_ROUTERS_FILE),
                ROUTERS_HEADER,
                &self.routers,
            )?;
        }
        Ok(identities)
    }
}

/// A list of names (an absent file is an empty list).
fn read_names(path: &Path) -> Result<Vec<RobotId>, FleetError> {
    let text = match std::fs::read_to_string(path) {
        Ok(text) => text,
        Err(error) if error.kind() == std::io::ErrorKind::NotFound => return Ok(Vec::new()),
        Err(source) => {
            return Err(FleetError::Io {
                path: path.to_owned(),
                source,
            });
        }
    };
    parse_enrolled(&text).map_err(|error| FleetError::Enrolled {
        path: path.to_owned(),
        message: error.to_string(),
    })
}

/// Writes a list of names whole or not at all (a temporary file renamed over it), so
/// an interrupted revocation cannot leave a truncated list behind.
fn write_names(path: &Path, header: &str, names: &[RobotId]) -> Result<(), FleetError> {
    let mut text = format!("{header}\n");
    for name in names {
        text.push_str(name.as_str());
        text.push('\n');
    }
    let temporary = path.with_extension("txt.new");
    write_public(&temporary, &text)?;
    std::fs::rename(&temporary, path).map_err(io(path))
}

/// Whether `dir` holds a fleet CA.
pub fn is_initialised(dir: &Path) -> bool {
    dir.join(CA_KEY_FILE).exists()
}

/// Makes `identity/` for `common_name`, signed by the CA in `dir`.
fn issue(
    dir: &Path,
    identity: &Path,
    common_name: &str,
    names: &[String],
) -> Result<(), FleetError> {
    let ca_key_path = dir.join(CA_KEY_FILE);
    let ca_key_pem = std::fs::read_to_string(&ca_key_path).map_err(io(&ca_key_path))?;
    let ca_key = KeyPair::from_pem(&ca_key_pem)?;
    let ca_certificate_path = dir.join(CA_CERTIFICATE_FILE);
    let ca_pem = std::fs::read_to_string(&ca_certificate_path).map_err(io(&ca_certificate_path))?;
    let issuer = Issuer::from_ca_cert_pem(&ca_pem, &ca_key)?;

    let mut all_names: Vec<String> = LOOPBACK_NAMES.iter().map(|n| (*n).to_owned()).collect();
    for name in names {
        if !all_names.contains(name) {
            all_names.push(name.clone());
        }
    }
    let mut params =
        CertificateParams::new(all_names.clone()).map_err(|error| FleetError::Name {
            name: all_names.join(", "),
            message: error.to_string(),
        })?;
    let mut distinguished_name = DistinguishedName::new();
    distinguished_name.push(DnType::CommonName, common_name);
    distinguished_name.push(DnType::OrganizationName, "seatrack fleet");
    params.distinguished_name = distinguished_name;
    params.key_usages = vec![
        KeyUsagePurpose::DigitalSignature,
        KeyUsagePurpose::KeyEncipherment,
    ];
    // Every node both accepts and opens links.
    params.extended_key_usages = vec![
        ExtendedKeyUsagePurpose::ServerAuth,
        ExtendedKeyUsagePurpose::ClientAuth,
    ];
    params.use_authority_key_identifier_extension = true;
    let (from, to) = validity(NODE_YEARS);
    params.not_before = rcgen::date_time_ymd(from, 1, 1);
    params.not_after = rcgen::date_time_ymd(to, 1, 1);
    let key = KeyPair::generate()?;
    let certificate = params.signed_by(&key, &issuer)?;

    std::fs::create_dir_all(identity).map_err(io(identity))?;
    write_public(&identity.join(IDENTITY_CA_FILE), &ca_pem)?;
    write_public(
        &identity.join(IDENTITY_CERTIFICATE_FILE),
        &certificate.pem(),
    )?;
    write_private(&identity.join(IDENTITY_KEY_FILE), &key.serialize_pem())?;
    Ok(())
}

fn ca_params() -> Result<CertificateParams, FleetError> {
    let mut params = CertificateParams::new(Vec::<String>::new())?;
    let mut distinguished_name = DistinguishedName::new();
    distinguished_name.push(DnType::CommonName, "seatrack fleet CA");
    distinguished_name.push(DnType::OrganizationName, "seatrack fleet");
    params.distinguished_name = distinguished_name;
    params.is_ca = IsCa::Ca(BasicConstraints::Constrained(0));
    params.key_usages = vec![
        KeyUsagePurpose::KeyCertSign,
        KeyUsagePurpose::CrlSign,
        KeyUsagePurpose::DigitalSignature,
    ];
    let (from, to) = validity(CA_YEARS);
    params.not_before = rcgen::date_time_ymd(from, 1, 1);
    params.not_after = rcgen::date_time_ymd(to, 1, 1);
    Ok(params)
}

/// Valid from January 1st of last year to January 1st `years` from now (year
/// resolution is plenty, and the clock of a robot just booted is often behind).
fn validity(years: i32) -> (i32, i32) {
    let seconds = SystemTime::now()
        .duration_since(UNIX_EPOCH)
        .map(|d| d.as_secs())
        .unwrap_or(0);
    let year = 1970 + (seconds / 31_556_952) as i32;
    (year - 1, year + years)
}

fn write_public(path: &Path, text: &str) -> Result<(), FleetError> {
    std::fs::write(path, text).map_err(io(path))
}

fn write_private(path: &Path, text: &str) -> Result<(), FleetError> {
    let mut file = std::fs::OpenOptions::new()
        .write(true)
        .create(true)
        .truncate(true)
        .mode(0o600)
        .open(path)
        .map_err(io(path))?;
    file.write_all(text.as_bytes()).map_err(io(path))
}

/// `seatrack fleet ...`.
#[derive(Debug, Clone, clap::Args)]
pub struct FleetArgs {
    #[command(subcommand)]
    pub command: FleetCommand,
}

#[derive(Debug, Clone, clap::Subcommand)]
pub enum FleetCommand {
    /// Make the fleet's CA and the shore's identity in DIR
    Init {
        /// The fleet directory
        #[arg(long, value_name = "DIR")]
        dir: PathBuf,
        /// Host name or address robots reach the shore by (repeatable; loopback is always in)
        #[arg(long = "shore-name", value_name = "NAME")]
        shore_names: Vec<String>,
    },
    /// Give a robot its key pair and certificate (DIR/robots/ROBOT_ID, to copy to the Pi),
    /// and add it to the shore's and every router's enrolled robots
    Enroll {
        /// The robot's id (the certificate's common name)
        robot_id: RobotId,
        /// The fleet directory
        #[arg(long, value_name = "DIR")]
        dir: PathBuf,
        /// Host name or address the robot is reached by when it listens (repeatable)
        #[arg(long = "name", value_name = "NAME")]
        names: Vec<String>,
    },
    /// Give a Zenoh router (seatrack router) its key pair, certificate and access
    /// control lists (DIR/routers/NAME, to copy to its host); a router carries every
    /// robot's traffic and is trusted with all of it, and is never a robot
    EnrollRouter {
        /// The router's name (the certificate's common name; not a robot id)
        name: RobotId,
        /// The fleet directory
        #[arg(long, value_name = "DIR")]
        dir: PathBuf,
        /// Host name or address robots and other routers reach it by (repeatable)
        #[arg(long = "name", value_name = "ADDRESS")]
        names: Vec<String>,
    },
    /// Retire a robot or a router for good: out of every access control list, its key
    /// copy deleted, its name never enrolled again (restart the shore and routers)
    Revoke {
        /// The robot's id or the router's name
        name: RobotId,
        /// The fleet directory
        #[arg(long, value_name = "DIR")]
        dir: PathBuf,
    },
}

/// Runs `seatrack fleet ...`, printing what it made.
pub fn run(args: &FleetArgs) -> Result<(), FleetError> {
    match &args.command {
        FleetCommand::Init { dir, shore_names } => {
            let made = init(dir, shore_names)?;
            println!("fleet CA      {}", made.ca_certificate.display());
            println!(
                "shore         {} (seatrack shore --identity {})",
                made.shore_identity.display(),
                made.shore_identity.display()
            );
            println!(
                "keep {} secret: it signs every robot",
                dir.join(CA_KEY_FILE).display()
            );
        }
        FleetCommand::Enroll {
            robot_id,
            dir,
            names,
        } => {
            let identity = enroll(dir, robot_id, names)?;
            println!("robot {robot_id}  {}", identity.display());
            println!(
                "copy it to the robot and run: seatrack edge --identity <copied dir> --connect tls/<shore>:7447"
            );
            println!(
                "restart the shore so its access control admits {robot_id}{}",
                routers_too(dir)
            );
        }
        FleetCommand::EnrollRouter { name, dir, names } => {
            let identity = enroll_router(dir, name, names)?;
            println!("router {name}  {}", identity.display());
            println!(
                "copy it to the router's host and run: seatrack router --identity <copied dir>"
            );
            println!(
                "restart the shore and the other routers (with their updated {ENROLLED_ROUTERS_FILE}) so their access control admits {name}"
            );
        }
        FleetCommand::Revoke { name, dir } => {
            let revoked = revoke(dir, name)?;
            println!(
                "revoked {} {name}: in {}, never enrolled again",
                revoked.kind,
                dir.join(REVOKED_FILE).display()
            );
            if let Some(key) = &revoked.deleted_key {
                println!("deleted {}", key.display());
            }
            for identity in &revoked.updated {
                println!("removed from {}", identity.display());
            }
            println!(
                "zenoh's access control is fixed when a session starts: {name}'s certificate still gets through until you restart the shore{}",
                routers_too(dir)
            );
        }
    }
    Ok(())
}

/// What to add to "restart the shore" when the fleet has routers.
fn routers_too(dir: &Path) -> String {
    match enrolled_routers(&dir.join(SHORE_DIR)) {
        Ok(routers) if !routers.is_empty() => format!(
            ", and copy {ENROLLED_ROBOTS_FILE} and {ENROLLED_ROUTERS_FILE} from {} to each router's host and restart it",
            dir.join(ROUTERS_DIR).join("<name>").display()
        ),
        _ => String::new(),
    }
}

#[cfg(test)]
mod tests;
