//! A throwaway PKI for one machine: the demo, the benchmarks and the tests make a CA and every
//! identity of their fleet in a temporary folder, so their mesh runs with mutual TLS and access
//! control exactly as a deployment does.

use std::path::Path;

use avery_pki::{Pki, Request, Role};

use crate::acl::{Fleet, RouterEntry};
use crate::{Error, Transport};

/// A temporary PKI folder holding a CA and every identity of `fleet` (removed on drop).
pub struct LocalPki {
    dir: tempfile::TempDir,
    pki: Pki,
    fleet: Fleet,
}

/// The id of the router a [`LocalPki`] adds when its fleet names none.
pub const LOCAL_ROUTER: &str = "router";

impl LocalPki {
    /// Makes the CA and issues every identity of `fleet` (plus a router `router` if it has none).
    pub fn new(fleet: Fleet) -> Result<Self, Error> {
        Self::with_router_names(fleet, &[])
    }

    /// The same, the routers' certificates also naming `names` (IP addresses or DNS names they
    /// are reached at besides loopback: a veth's address, say).
    pub fn with_router_names(mut fleet: Fleet, names: &[String]) -> Result<Self, Error> {
        if fleet.routers.is_empty() {
            fleet.routers.push(RouterEntry::named(LOCAL_ROUTER));
        }
        fleet.check()?;
        let dir = tempfile::Builder::new()
            .prefix("avery-pki-")
            .tempdir()
            .map_err(|e| Error::Zenoh(format!("a temporary PKI folder: {e}")))?;
        let requests: Vec<Request> = fleet
            .identities()
            .into_iter()
            .map(|(role, id)| {
                let mut r = Request::new(role, &id);
                if role == Role::Router {
                    r.sans.extend(names.iter().cloned());
                }
                r
            })
            .collect();
        let pki = Pki::init(dir.path(), &requests)?;
        Ok(Self { dir, pki, fleet })
    }

    /// The folder (what `--pki` takes).
    pub fn dir(&self) -> &Path {
        self.dir.path()
    }

    /// The fleet its router admits.
    pub fn fleet(&self) -> &Fleet {
        &self.fleet
    }

    /// The PKI itself (to issue more identities).
    pub fn pki(&self) -> &Pki {
        &self.pki
    }

    /// Issues one more identity (one the router's access control does not name is admitted by
    /// TLS but may do nothing).
    pub fn issue(&self, role: Role, id: &str) -> Result<(), Error> {
        self.pki.issue(&Request::new(role, id))?;
        Ok(())
    }

    /// Mutual TLS as `id`.
    pub fn transport(&self, id: &str) -> Result<Transport, Error> {
        Ok(Transport::Tls(self.pki.identity(id)?))
    }

    /// The fleet's first router, listening on `endpoint` with the fleet's access control.
    pub fn router_config(&self, endpoint: &str) -> Result<crate::Config, Error> {
        crate::router_config(
            endpoint,
            &self.transport(&self.fleet.routers[0].id)?,
            Some(&self.fleet),
        )
    }

    /// A client `id` of the router at `endpoint`.
    pub fn client_config(&self, id: &str, endpoint: &str) -> Result<crate::Config, Error> {
        crate::client_config(&[endpoint.to_string()], &self.transport(id)?)
    }
}
