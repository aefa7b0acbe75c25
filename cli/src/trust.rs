//! `avery pki` (the mesh's CA and identities), `avery router-config` (the routers' files from
//! the fleet description) and `avery users` (the dashboard's operators).

use std::io::BufRead;
use std::path::PathBuf;

use anyhow::{bail, Context};
use avery_dashboard::auth::{Role as UserRole, Users};
use avery_mesh::acl::Fleet;
use avery_pki::{Pki, Request, Role};
use clap::Subcommand;

/// `avery pki ...`.
#[derive(Subcommand)]
pub enum PkiCommand {
    /// Make a CA in DIR and the identities of a fleet (by default the one router-config/fleet.json describes).
    Init {
        /// The folder (created; one that already holds a CA is refused).
        #[arg(long)]
        dir: PathBuf,
        /// Whose identities to issue.
        #[arg(long, default_value_os_t = avery_mesh::router_config_dir().join("fleet.json"))]
        fleet: PathBuf,
        /// Only the CA, no identities.
        #[arg(long)]
        ca_only: bool,
    },
    /// Add one identity, signed by DIR's CA.
    Issue {
        /// The PKI folder.
        #[arg(long)]
        dir: PathBuf,
        /// uav, worker, dashboard or router.
        #[arg(long)]
        role: String,
        /// Its id: the certificate's common name, which the routers' access control names.
        #[arg(long)]
        id: String,
        /// A DNS name or IP address the identity is reached at (routers; repeatable).
        #[arg(long = "san")]
        sans: Vec<String>,
    },
}

/// `avery router-config ...`.
#[derive(Subcommand)]
pub enum RouterConfigCommand {
    /// Write each router's configuration (mutual TLS, the fleet's access control) from the fleet description.
    Generate {
        /// The fleet description.
        #[arg(long, default_value_os_t = avery_mesh::router_config_dir().join("fleet.json"))]
        fleet: PathBuf,
        /// Where the files go (default: beside the fleet file).
        #[arg(long)]
        out: Option<PathBuf>,
        /// Write nothing; fail if a file differs from what the fleet gives.
        #[arg(long)]
        check: bool,
    },
}

/// `avery users ...`.
#[derive(Subcommand)]
pub enum UsersCommand {
    /// Add an operator or viewer to a users file (created if missing); the password is read from
    /// the first line of standard input, or generated and printed.
    Add {
        /// The users file.
        #[arg(long)]
        file: PathBuf,
        /// User name.
        #[arg(long)]
        user: String,
        /// operator (may post intents) or viewer (reads only).
        #[arg(long, default_value = "viewer")]
        role: String,
        /// Read the password from standard input instead of generating one.
        #[arg(long)]
        password_stdin: bool,
    },
}

/// Runs `avery pki`.
pub fn pki(command: PkiCommand) -> anyhow::Result<()> {
    match command {
        PkiCommand::Init {
            dir,
            fleet,
            ca_only,
        } => {
            let requests: Vec<Request> = if ca_only {
                Vec::new()
            } else {
                let fleet = Fleet::load(&fleet)?;
                fleet
                    .identities()
                    .into_iter()
                    .map(|(role, id)| Request::new(role, &id))
                    .collect()
            };
            Pki::init(&dir, &requests)?;
            println!("pki: {} (CA ca.pem; keys mode 0600)", dir.display());
            for r in &requests {
                println!("  {} {}: {}.pem {}.key", r.role, r.id, r.id, r.id);
            }
            Ok(())
        }
        PkiCommand::Issue {
            dir,
            role,
            id,
            sans,
        } => {
            let role: Role = role.parse()?;
            let mut request = Request::new(role, &id);
            request.sans.extend(sans);
            let files = Pki::open(&dir)?.issue(&request)?;
            println!(
                "{role} {id}: {} {}",
                files.cert.display(),
                files.key.display()
            );
            Ok(())
        }
    }
}

/// Runs `avery router-config`.
pub fn router_config(command: RouterConfigCommand) -> anyhow::Result<()> {
    let RouterConfigCommand::Generate {
        fleet: path,
        out,
        check,
    } = command;
    let fleet = Fleet::load(&path)?;
    let out = out.unwrap_or_else(|| path.parent().map(PathBuf::from).unwrap_or_default());
    let mut stale = Vec::new();
    for router in &fleet.routers {
        let file = out.join(&router.file);
        let text = fleet.router_file(router);
        if check {
            if std::fs::read_to_string(&file).ok().as_deref() != Some(text.as_str()) {
                stale.push(file.display().to_string());
            }
        } else {
            std::fs::write(&file, text).with_context(|| file.display().to_string())?;
            println!("wrote {} (router {})", file.display(), router.id);
        }
    }
    if !stale.is_empty() {
        bail!(
            "these differ from {}: {} (run `avery router-config generate`)",
            path.display(),
            stale.join(", ")
        );
    }
    Ok(())
}

/// Runs `avery users`.
pub fn users(command: UsersCommand) -> anyhow::Result<()> {
    let UsersCommand::Add {
        file,
        user,
        role,
        password_stdin,
    } = command;
    let role: UserRole = role
        .parse()
        .map_err(|e| anyhow::anyhow!("--role {role:?}: {e}"))?;
    let mut users = if file.exists() {
        Users::load(&file)?
    } else {
        Users::default()
    };
    let password = if password_stdin {
        let mut line = String::new();
        std::io::stdin().lock().read_line(&mut line)?;
        line.trim_end_matches(['\r', '\n']).to_string()
    } else {
        avery_dashboard::auth::generate_password()?
    };
    users.add(&user, role, &password)?;
    users.save(&file)?;
    if password_stdin {
        println!("added {user} ({role}) to {}", file.display());
    } else {
        println!("login: {user} {password}");
    }
    Ok(())
}
