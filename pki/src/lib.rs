//! The mesh's identities. Every process holds an X.509 certificate signed by the mesh's own CA:
//! its common name is the process's id (`uav-1`, `worker-1`, `dashboard`, a router's name),
//! which Zenoh's access control matches, and its organizational unit is its role.
//!
//! A PKI folder holds `ca.pem` and `ca.key` (the authority) and, per identity, `<id>.pem` and
//! `<id>.key`. Keys are written with mode 0600, by rename, so a crash never leaves half a key.
//! rcgen (from the rustls project) does every piece of cryptography here.

use std::fmt;
use std::io::Write;
use std::path::{Path, PathBuf};
use std::str::FromStr;

use rcgen::{
    BasicConstraints, CertificateParams, DistinguishedName, DnType, ExtendedKeyUsagePurpose, IsCa,
    Issuer, KeyPair, KeyUsagePurpose, SanType,
};

/// Why a PKI operation failed.
#[derive(Debug, thiserror::Error)]
pub enum Error {
    /// A file could not be read or written.
    #[error("{path}: {source}")]
    Io {
        /// The file.
        path: PathBuf,
        /// Cause.
        source: std::io::Error,
    },
    /// The folder already has a CA (init never overwrites one).
    #[error("{0} already holds a CA (ca.pem); use `avery pki issue` to add identities, or another --dir")]
    CaExists(PathBuf),
    /// The folder has no CA.
    #[error("{0} holds no CA (ca.pem, ca.key): run `avery pki init --dir {0}` first")]
    NoCa(PathBuf),
    /// An identity exists already.
    #[error("{0} already exists: identities are never overwritten (remove it to reissue)")]
    Exists(PathBuf),
    /// No such identity in the folder.
    #[error("no identity {id} in {dir} (expected {id}.pem and {id}.key): `avery pki issue --dir {dir} --role ROLE --id {id}`")]
    NoIdentity {
        /// Id.
        id: String,
        /// Folder.
        dir: PathBuf,
    },
    /// Not a valid id (it becomes a key chunk and a common name).
    #[error("bad id {0:?}: use 1-64 of A-Z a-z 0-9 _ -")]
    BadId(String),
    /// Not a role.
    #[error("bad role {0:?}: one of uav, worker, dashboard, router")]
    BadRole(String),
    /// A certificate the folder holds cannot be used.
    #[error("{path}: {message}")]
    BadCertificate {
        /// The file.
        path: PathBuf,
        /// What is wrong.
        message: String,
    },
    /// rcgen refused.
    #[error("certificate generation: {0}")]
    Generate(#[from] rcgen::Error),
}

/// What a process may do in the mesh (the access control's subjects are grouped by it).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub enum Role {
    /// A drone (UAV agent).
    Uav,
    /// A tail worker.
    Worker,
    /// An operators' dashboard.
    Dashboard,
    /// A Zenoh router.
    Router,
}

impl Role {
    /// Every role.
    pub const ALL: [Role; 4] = [Role::Uav, Role::Worker, Role::Dashboard, Role::Router];

    /// The role's name (`uav`, `worker`, `dashboard`, `router`), as written in certificates.
    pub fn as_str(self) -> &'static str {
        match self {
            Role::Uav => "uav",
            Role::Worker => "worker",
            Role::Dashboard => "dashboard",
            Role::Router => "router",
        }
    }
}

impl fmt::Display for Role {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.as_str())
    }
}

impl FromStr for Role {
    type Err = Error;
    fn from_str(s: &str) -> Result<Self, Error> {
        Role::ALL
            .into_iter()
            .find(|r| r.as_str() == s)
            .ok_or_else(|| Error::BadRole(s.chars().take(40).collect()))
    }
}

/// Checks an id: 1-64 of `[A-Za-z0-9_-]` (one key chunk, one common name, one file name).
pub fn check_id(id: &str) -> Result<(), Error> {
    let ok = !id.is_empty()
        && id.len() <= 64
        && id
            .bytes()
            .all(|b| b.is_ascii_alphanumeric() || b == b'-' || b == b'_');
    if ok {
        Ok(())
    } else {
        Err(Error::BadId(id.chars().take(80).collect()))
    }
}

/// The files of one identity, as Zenoh's TLS configuration wants them.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct IdentityFiles {
    /// The identity's id (its certificate's common name).
    pub id: String,
    /// The CA that signs every member of the mesh (`ca.pem`).
    pub ca: PathBuf,
    /// The identity's certificate (`<id>.pem`).
    pub cert: PathBuf,
    /// Its private key (`<id>.key`, mode 0600).
    pub key: PathBuf,
}

/// What to issue.
#[derive(Debug, Clone)]
pub struct Request {
    /// Id (common name).
    pub id: String,
    /// Role (organizational unit).
    pub role: Role,
    /// DNS names or IP addresses the identity serves on (routers: what clients connect to).
    pub sans: Vec<String>,
}

impl Request {
    /// An identity with no extra names (a router gets `localhost` and `127.0.0.1`).
    pub fn new(role: Role, id: &str) -> Self {
        let sans = if role == Role::Router {
            vec!["localhost".into(), "127.0.0.1".into()]
        } else {
            Vec::new()
        };
        Self {
            id: id.to_string(),
            role,
            sans,
        }
    }
}

/// A PKI folder.
#[derive(Debug, Clone)]
pub struct Pki {
    dir: PathBuf,
}

const CA_DAYS: i64 = 3650;
const LEAF_DAYS: i64 = 825;

impl Pki {
    /// Creates the folder's CA (refusing a folder that has one) and issues `identities`.
    pub fn init(dir: &Path, identities: &[Request]) -> Result<Self, Error> {
        std::fs::create_dir_all(dir).map_err(|source| Error::Io {
            path: dir.to_path_buf(),
            source,
        })?;
        let pki = Self {
            dir: dir.to_path_buf(),
        };
        if pki.ca_pem().exists() || pki.ca_key().exists() {
            return Err(Error::CaExists(dir.to_path_buf()));
        }
        let key = KeyPair::generate()?;
        let mut params = CertificateParams::default();
        let mut dn = DistinguishedName::new();
        dn.push(DnType::CommonName, "AVERY mesh CA");
        dn.push(DnType::OrganizationName, "AVERY mesh");
        params.distinguished_name = dn;
        params.is_ca = IsCa::Ca(BasicConstraints::Constrained(0));
        params.key_usages = vec![
            KeyUsagePurpose::KeyCertSign,
            KeyUsagePurpose::CrlSign,
            KeyUsagePurpose::DigitalSignature,
        ];
        validity(&mut params, CA_DAYS);
        let cert = params.self_signed(&key)?;
        write_secret(&pki.ca_key(), key.serialize_pem().as_bytes())?;
        write_public(&pki.ca_pem(), cert.pem().as_bytes())?;
        for r in identities {
            pki.issue(r)?;
        }
        Ok(pki)
    }

    /// An existing folder (it must hold `ca.pem`).
    pub fn open(dir: &Path) -> Result<Self, Error> {
        let pki = Self {
            dir: dir.to_path_buf(),
        };
        if !pki.ca_pem().exists() {
            return Err(Error::NoCa(dir.to_path_buf()));
        }
        Ok(pki)
    }

    /// The folder.
    pub fn dir(&self) -> &Path {
        &self.dir
    }

    /// `ca.pem`.
    pub fn ca_pem(&self) -> PathBuf {
        self.dir.join("ca.pem")
    }

    fn ca_key(&self) -> PathBuf {
        self.dir.join("ca.key")
    }

    /// Issues one identity signed by the folder's CA (which needs `ca.key`).
    pub fn issue(&self, request: &Request) -> Result<IdentityFiles, Error> {
        check_id(&request.id)?;
        let files = self.files_unchecked(&request.id);
        for p in [&files.cert, &files.key] {
            if p.exists() {
                return Err(Error::Exists(p.clone()));
            }
        }
        let ca_key_pem = read(&self.ca_key()).map_err(|e| {
            if self.ca_key().exists() {
                e
            } else {
                Error::NoCa(self.dir.clone())
            }
        })?;
        let ca_key = KeyPair::from_pem(&ca_key_pem).map_err(|e| Error::BadCertificate {
            path: self.ca_key(),
            message: e.to_string(),
        })?;
        let ca_pem = read(&self.ca_pem())?;
        let issuer =
            Issuer::from_ca_cert_pem(&ca_pem, ca_key).map_err(|e| Error::BadCertificate {
                path: self.ca_pem(),
                message: e.to_string(),
            })?;

        let key = KeyPair::generate()?;
        let mut params = CertificateParams::default();
        let mut dn = DistinguishedName::new();
        dn.push(DnType::CommonName, request.id.as_str());
        dn.push(DnType::OrganizationalUnitName, request.role.as_str());
        dn.push(DnType::OrganizationName, "AVERY mesh");
        params.distinguished_name = dn;
        params.subject_alt_names = request
            .sans
            .iter()
            .map(|s| san(s))
            .collect::<Result<_, _>>()?;
        params.is_ca = IsCa::ExplicitNoCa;
        params.key_usages = vec![KeyUsagePurpose::DigitalSignature];
        // Routers are servers to their clients and clients of their upstream router; the others
        // only ever connect, but one usage set keeps every identity valid for either side.
        params.extended_key_usages = vec![
            ExtendedKeyUsagePurpose::ServerAuth,
            ExtendedKeyUsagePurpose::ClientAuth,
        ];
        params.use_authority_key_identifier_extension = true;
        validity(&mut params, LEAF_DAYS);
        let cert = params.signed_by(&key, &issuer)?;
        write_secret(&files.key, key.serialize_pem().as_bytes())?;
        write_public(&files.cert, cert.pem().as_bytes())?;
        Ok(files)
    }

    fn files_unchecked(&self, id: &str) -> IdentityFiles {
        IdentityFiles {
            id: id.to_string(),
            ca: self.ca_pem(),
            cert: self.dir.join(format!("{id}.pem")),
            key: self.dir.join(format!("{id}.key")),
        }
    }

    /// The files of `id`, which must exist.
    pub fn identity(&self, id: &str) -> Result<IdentityFiles, Error> {
        check_id(id)?;
        let files = self.files_unchecked(id);
        if !files.cert.exists() || !files.key.exists() {
            return Err(Error::NoIdentity {
                id: id.to_string(),
                dir: self.dir.clone(),
            });
        }
        Ok(files)
    }

    /// The role written in `id`'s certificate.
    pub fn role_of(&self, id: &str) -> Result<Role, Error> {
        let files = self.identity(id)?;
        let pem = read(&files.cert)?;
        let bad = |message: String| Error::BadCertificate {
            path: files.cert.clone(),
            message,
        };
        let (_, pem) =
            x509_parser::pem::parse_x509_pem(pem.as_bytes()).map_err(|e| bad(e.to_string()))?;
        let cert = pem.parse_x509().map_err(|e| bad(e.to_string()))?;
        let cn = cert
            .subject()
            .iter_common_name()
            .next()
            .and_then(|a| a.as_str().ok())
            .ok_or_else(|| bad("no common name".into()))?;
        if cn != id {
            return Err(bad(format!("its common name is {cn:?}, not {id:?}")));
        }
        let ou = cert
            .subject()
            .iter_organizational_unit()
            .next()
            .and_then(|a| a.as_str().ok())
            .ok_or_else(|| bad("no role (organizational unit)".into()))?;
        ou.parse()
    }
}

fn validity(params: &mut CertificateParams, days: i64) {
    let now = time::OffsetDateTime::now_utc();
    // An hour back, for clocks that disagree a little.
    params.not_before = now - time::Duration::hours(1);
    params.not_after = now + time::Duration::days(days);
}

fn san(s: &str) -> Result<SanType, Error> {
    Ok(match s.parse::<std::net::IpAddr>() {
        Ok(ip) => SanType::IpAddress(ip),
        Err(_) => SanType::DnsName(s.try_into().map_err(|_| Error::BadId(s.to_string()))?),
    })
}

fn read(path: &Path) -> Result<String, Error> {
    std::fs::read_to_string(path).map_err(|source| Error::Io {
        path: path.to_path_buf(),
        source,
    })
}

fn write_with_mode(path: &Path, bytes: &[u8], mode: u32) -> Result<(), Error> {
    use std::os::unix::fs::OpenOptionsExt;
    let io = |source| Error::Io {
        path: path.to_path_buf(),
        source,
    };
    let tmp = path.with_extension("partial");
    let _ = std::fs::remove_file(&tmp);
    let mut f = std::fs::OpenOptions::new()
        .write(true)
        .create_new(true)
        .mode(mode)
        .open(&tmp)
        .map_err(io)?;
    f.write_all(bytes).map_err(io)?;
    f.sync_all().map_err(io)?;
    std::fs::rename(&tmp, path).map_err(io)
}

fn write_secret(path: &Path, bytes: &[u8]) -> Result<(), Error> {
    write_with_mode(path, bytes, 0o600)
}

fn write_public(path: &Path, bytes: &[u8]) -> Result<(), Error> {
    write_with_mode(path, bytes, 0o644)
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::os::unix::fs::PermissionsExt;

    #[test]
    fn init_issues_identities_with_their_roles_and_private_keys() {
        let dir = tempfile::tempdir().unwrap();
        let pki = Pki::init(
            dir.path(),
            &[
                Request::new(Role::Uav, "uav-1"),
                Request::new(Role::Router, "cloud"),
            ],
        )
        .unwrap();
        assert_eq!(pki.role_of("uav-1").unwrap(), Role::Uav);
        assert_eq!(pki.role_of("cloud").unwrap(), Role::Router);
        let w = pki.issue(&Request::new(Role::Worker, "worker-1")).unwrap();
        assert_eq!(pki.role_of("worker-1").unwrap(), Role::Worker);
        for key in [
            w.key,
            dir.path().join("ca.key"),
            dir.path().join("uav-1.key"),
        ] {
            assert_eq!(
                std::fs::metadata(&key).unwrap().permissions().mode() & 0o777,
                0o600,
                "{}",
                key.display()
            );
        }
    }

    #[test]
    fn nothing_is_overwritten_and_bad_input_is_refused() {
        let dir = tempfile::tempdir().unwrap();
        let pki = Pki::init(dir.path(), &[Request::new(Role::Uav, "uav-1")]).unwrap();
        let before = std::fs::read(dir.path().join("ca.pem")).unwrap();
        assert!(matches!(
            Pki::init(dir.path(), &[]),
            Err(Error::CaExists(_))
        ));
        assert_eq!(std::fs::read(dir.path().join("ca.pem")).unwrap(), before);
        assert!(matches!(
            pki.issue(&Request::new(Role::Worker, "uav-1")),
            Err(Error::Exists(_))
        ));
        assert!(matches!(
            pki.issue(&Request::new(Role::Worker, "a/b")),
            Err(Error::BadId(_))
        ));
        assert!(matches!("pilot".parse::<Role>(), Err(Error::BadRole(_))));
        assert!(matches!(
            pki.identity("uav-9"),
            Err(Error::NoIdentity { .. })
        ));
        let empty = tempfile::tempdir().unwrap();
        assert!(matches!(Pki::open(empty.path()), Err(Error::NoCa(_))));
    }
}
