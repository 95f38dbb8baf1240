//! `seatrack fleet`: the fleet's keys. `init` makes a certificate authority and the
//! shore's identity; `enroll` gives a robot its own key pair and a certificate signed
//! by the CA whose common name is the robot id, and adds the robot to the shore's
//! list of enrolled robots (from which the shore's Zenoh access control is generated,
//! `seatrack_common::session::AccessControl`).
//!
//! A fleet directory:
//!
//! ```text
//! D/ca.crt, D/ca.key          the CA (keep ca.key off the robots and the network)
//! D/shore/                    the shore's identity: ca.crt node.crt node.key robots.txt
//! D/robots/<robot_id>/        a robot's identity, copied to the Pi: ca.crt node.crt node.key
//! ```
//!
//! Keys are ECDSA P-256 (rcgen with ring), written with mode 0600.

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
    ENROLLED_ROBOTS_FILE, IDENTITY_CA_FILE, IDENTITY_CERTIFICATE_FILE, IDENTITY_KEY_FILE,
    SHORE_COMMON_NAME, parse_enrolled,
};

pub const CA_CERTIFICATE_FILE: &str = "ca.crt";
pub const CA_KEY_FILE: &str = "ca.key";
pub const SHORE_DIR: &str = "shore";
pub const ROBOTS_DIR: &str = "robots";
/// Names every shore and robot certificate carries, so loopback endpoints verify.
const LOOPBACK_NAMES: [&str; 3] = ["localhost", "127.0.0.1", "::1"];
/// Years a CA and a node certificate are valid for.
const CA_YEARS: i32 = 10;
const NODE_YEARS: i32 = 3;

/// Why a fleet command failed.
#[derive(Debug, thiserror::Error)]
pub enum FleetError {
    #[error("{0} already holds a fleet CA: refusing to overwrite it")]
    AlreadyInitialised(PathBuf),
    #[error("{0} holds no fleet CA: run `seatrack fleet init --dir {0}` first")]
    NotInitialised(PathBuf),
    #[error("robot {0} is already enrolled (its identity is in {1})")]
    AlreadyEnrolled(RobotId, PathBuf),
    #[error("{SHORE_COMMON_NAME:?} is the shore's name and cannot be a robot id")]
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
    let robots = shore_identity.join(ENROLLED_ROBOTS_FILE);
    write_public(
        &robots,
        "# robots enrolled in this fleet (seatrack fleet enroll), one id a line\n",
    )?;
    Ok(Initialised {
        ca_certificate: ca_certificate_path,
        shore_identity,
    })
}

/// Enrols `robot_id`: its identity directory under `dir/robots/`, ready to copy to
/// the robot, and its id added to the shore's enrolled robots. `names` are extra host
/// names or addresses the robot's certificate is valid for (when the shore connects to
/// a listening robot).
pub fn enroll(dir: &Path, robot_id: &RobotId, names: &[String]) -> Result<PathBuf, FleetError> {
    if robot_id.as_str() == SHORE_COMMON_NAME {
        return Err(FleetError::ReservedName);
    }
    if !dir.join(CA_KEY_FILE).exists() {
        return Err(FleetError::NotInitialised(dir.to_owned()));
    }
    let identity = dir.join(ROBOTS_DIR).join(robot_id.as_str());
    if identity.join(IDENTITY_KEY_FILE).exists() {
        return Err(FleetError::AlreadyEnrolled(robot_id.clone(), identity));
    }
    let mut all_names = vec![robot_id.to_string()];
    all_names.extend(names.iter().cloned());
    issue(dir, &identity, robot_id.as_str(), &all_names)?;
    let robots_path = dir.join(SHORE_DIR).join(ENROLLED_ROBOTS_FILE);
    if !enrolled(&dir.join(SHORE_DIR))?.contains(robot_id) {
        let mut file = std::fs::OpenOptions::new()
            .append(true)
            .create(true)
            .open(&robots_path)
            .map_err(io(&robots_path))?;
        writeln!(file, "{robot_id}").map_err(io(&robots_path))?;
    }
    Ok(identity)
}

/// The robots enrolled in the shore identity directory `shore_identity` (an absent
/// list is an empty fleet).
pub fn enrolled(shore_identity: &Path) -> Result<Vec<RobotId>, FleetError> {
    let path = shore_identity.join(ENROLLED_ROBOTS_FILE);
    let text = match std::fs::read_to_string(&path) {
        Ok(text) => text,
        Err(error) if error.kind() == std::io::ErrorKind::NotFound => return Ok(Vec::new()),
        Err(source) => return Err(FleetError::Io { path, source }),
    };
    parse_enrolled(&text).map_err(|error| FleetError::Enrolled {
        path,
        message: error.to_string(),
    })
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
    /// Give a robot its key pair and certificate (DIR/robots/ROBOT_ID, to copy to the Pi)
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
            println!("restart the shore so its access control admits {robot_id}");
        }
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn init_then_enroll_writes_identities_and_the_enrolled_list() {
        let dir = tempfile::tempdir().unwrap();
        let fleet = dir.path().join("fleet");
        init(&fleet, &["shore.example".into()]).unwrap();
        let robot = RobotId::new("sphere-01").unwrap();
        let identity = enroll(&fleet, &robot, &[]).unwrap();
        for file in [
            IDENTITY_CA_FILE,
            IDENTITY_CERTIFICATE_FILE,
            IDENTITY_KEY_FILE,
        ] {
            assert!(identity.join(file).is_file(), "{file}");
            assert!(fleet.join(SHORE_DIR).join(file).is_file(), "{file}");
        }
        let mode = std::fs::metadata(identity.join(IDENTITY_KEY_FILE))
            .unwrap()
            .permissions();
        assert_eq!(
            std::os::unix::fs::PermissionsExt::mode(&mode) & 0o777,
            0o600
        );
        assert_eq!(
            enrolled(&fleet.join(SHORE_DIR)).unwrap(),
            std::slice::from_ref(&robot)
        );

        // Refusals: a second init, a second enrolment, the shore's name, no CA.
        assert!(matches!(
            init(&fleet, &[]),
            Err(FleetError::AlreadyInitialised(_))
        ));
        assert!(matches!(
            enroll(&fleet, &robot, &[]),
            Err(FleetError::AlreadyEnrolled(..))
        ));
        assert!(matches!(
            enroll(&fleet, &RobotId::new("shore").unwrap(), &[]),
            Err(FleetError::ReservedName)
        ));
        assert!(matches!(
            enroll(&dir.path().join("none"), &robot, &[]),
            Err(FleetError::NotInitialised(_))
        ));
        let bad = enroll(
            &fleet,
            &RobotId::new("sphere-02").unwrap(),
            &["bäd.example".into()],
        );
        assert!(
            bad.unwrap_err()
                .to_string()
                .starts_with("invalid certificate name")
        );
    }
}
