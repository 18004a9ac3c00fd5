//! `[view]`: the live map view's address and browser limit.

use serde::{Deserialize, Serialize};

use super::error::Refusal;

/// `[view]`: the live map view for field tests (services/src/stages/view/).
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ViewSection {
    /// Address and port the page is served on (`127.0.0.1:8080`, loopback by default: the page
    /// shows where the vehicle is; give another interface's address only on a trusted network).
    #[serde(default = "default_view_listen")]
    pub listen: String,
    /// Browsers served at once (each its own thread and connection); more are refused with 503.
    #[serde(default = "default_view_clients")]
    pub max_clients: usize,
}

fn default_view_listen() -> String {
    "127.0.0.1:8080".into()
}
fn default_view_clients() -> usize {
    4
}

impl ViewSection {
    /// The listening address, checked.
    pub fn addr(&self) -> Result<std::net::SocketAddr, Refusal> {
        self.listen.parse().map_err(|_| {
            Refusal::Setting(format!(
                "[view] listen = {:?}: not an address and port such as 127.0.0.1:8080 or [::1]:8080",
                self.listen
            ))
        })
    }

    pub(super) fn validate(&self) -> Result<(), Refusal> {
        self.addr()?;
        if self.max_clients == 0 || self.max_clients > 64 {
            return Err("[view] max_clients must be in 1..=64".into());
        }
        Ok(())
    }
}
