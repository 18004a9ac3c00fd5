//! iceoryx2 plumbing shared by every stage and the launcher: the node, services with their QoS and
//! connect-time attributes, publishers that notify, subscribers that wait on events. (Just over 500
//! lines: the service QoS, the clean-up of dead nodes and the leftover report share iceoryx2's
//! configuration and belong together.)

use std::time::Duration;

use geoloc_ipc_types::{
    attr, ServiceNames, BUFFER, MAX_LOANS, MAX_NODES, MAX_PUBLISHERS, MAX_SUBSCRIBERS,
};
use iceoryx2::node::NodeView;
use iceoryx2::port::listener::Listener;
use iceoryx2::port::notifier::Notifier;
use iceoryx2::port::publisher::Publisher;
use iceoryx2::port::subscriber::Subscriber;
use iceoryx2::prelude::*;
use iceoryx2::service::attribute::{AttributeKey, AttributeValue, AttributeVerifier};

/// The iceoryx2 service flavour (inter-process).
pub type Svc = ipc::Service;

/// An error of the IPC layer, with what was being done.
#[derive(Debug, thiserror::Error)]
#[error("{what}: {msg}")]
pub struct IpcError {
    pub what: String,
    pub msg: String,
}

fn err(what: impl Into<String>, e: impl std::fmt::Debug) -> IpcError {
    IpcError {
        what: what.into(),
        msg: format!("{e:?}"),
    }
}

/// The iceoryx2 config of a pipeline instance: its own file prefix, so pipelines (and tests) on
/// one machine never see each other.
///
/// Only the launcher removes the resources of dead nodes ([`cleanup_dead_nodes`], before each
/// restart, at start and at the end), never a stage: iceoryx2 would otherwise have every node
/// clean up dead ones when it is created, opens a service or ends, and a stage killed while it
/// cleans (a hang, a fault, the watchdog) leaves that dead node marked "being cleaned up" for
/// good, its shared memory with it (seen once in the CI soak: 5 files left after a clean stop).
pub fn iox_config(instance: &str) -> Result<Config, IpcError> {
    let mut c = Config::default();
    c.global.prefix = FileName::new(format!("geoloc_{instance}_").as_bytes())
        .map_err(|e| err("iceoryx2 prefix", e))?;
    c.global.node.cleanup_dead_nodes_on_creation = false;
    c.global.node.cleanup_dead_nodes_on_destruction = false;
    c.global.service.cleanup_dead_nodes_on_open = false;
    Ok(c)
}

/// A node named after its role.
///
/// Every process of the pipeline gets the umask 077 here (before its node, inherited by the stages
/// the launcher starts): what iceoryx2 creates with the umask (its node folders) and the outputs
/// are owner-only. iceoryx2 makes the instance's node counter (`/dev/shm/geoloc_<instance>_*global_mgmt`)
/// readable and writable by every user (it sets mode 0666 explicitly, so a umask does not help).
/// No other program needs it (the name carries this pipeline's own prefix), so every process of
/// the pipeline makes it owner-only right after its node exists, and refuses to run on one that
/// another user created first (whoever owns it could renumber our nodes).
pub fn node(instance: &str, name: &str) -> Result<Node<Svc>, IpcError> {
    let cfg = iox_config(instance)?;
    nix::sys::stat::umask(nix::sys::stat::Mode::from_bits_truncate(0o077));
    secure_global_mgmt(instance)?;
    let node = NodeBuilder::new()
        .name(&NodeName::new(name).map_err(|e| err("node name", e))?)
        .config(&cfg)
        .signal_handling_mode(SignalHandlingMode::HandleTerminationRequests)
        .create::<Svc>()
        .map_err(|e| err("creating the iceoryx2 node", e))?;
    secure_global_mgmt(instance)?;
    // The node's folder of details and tags: iceoryx2 gives it group read and search (0750,
    // reapplied after mkdir, so the umask does not reach it).
    let dir = std::path::PathBuf::from(cfg.global.node_dir().to_string())
        .join(node.id().value().to_string());
    owner_only(&dir)?;
    Ok(node)
}

/// Clears the group and other bits of `p` (a file or folder this process owns).
fn owner_only(p: &std::path::Path) -> Result<(), IpcError> {
    use std::os::unix::fs::PermissionsExt;
    match std::fs::symlink_metadata(p) {
        Ok(m) if m.permissions().mode() & 0o077 != 0 => {
            let mode = m.permissions().mode() & 0o700;
            std::fs::set_permissions(p, std::fs::Permissions::from_mode(mode))
                .map_err(|e| err(format!("making {} owner-only", p.display()), e))
        }
        _ => Ok(()),
    }
}

/// The instance's iceoryx2 global management segments in `/dev/shm`: owned by this user (else an
/// error) and owner-only (made so when iceoryx2 left them open to everyone).
fn secure_global_mgmt(instance: &str) -> Result<(), IpcError> {
    use std::os::unix::fs::MetadataExt;
    let prefix = format!("geoloc_{instance}_");
    let Ok(rd) = std::fs::read_dir("/dev/shm") else {
        return Ok(());
    };
    let me = nix::unistd::geteuid().as_raw();
    for e in rd.flatten() {
        let n = e.file_name().to_string_lossy().to_string();
        if !(n.starts_with(&prefix) && n.ends_with("global_mgmt")) {
            continue;
        }
        let p = e.path();
        let Ok(m) = std::fs::symlink_metadata(&p) else {
            continue; // removed meanwhile
        };
        if m.uid() != me || !m.file_type().is_file() {
            return Err(IpcError {
                what: format!("iceoryx2 node counter {}", p.display()),
                msg: format!(
                    "owned by uid {} (this process runs as {me}) or not a plain file: another user \
                     created it; remove it, or give the pipeline another instance name",
                    m.uid()
                ),
            });
        }
        owner_only(&p)?;
    }
    Ok(())
}

/// What a stage connects with: services are created with these attributes and opening them
/// with other values fails, so a stage built for another database or camera refuses to run.
#[derive(Debug, Clone)]
pub struct Attrs {
    pub db_id: String,
    pub image: String,
    pub descriptors: String,
    /// [`geoloc_ipc_types::BUILD_ID`] of the process.
    pub build: String,
}

impl Attrs {
    /// The attributes of a database: its id, camera size and descriptor layout.
    pub fn of_database(db: &geoloc_core::db::Database) -> Self {
        let m = &db.manifest;
        let f = &m.features;
        Self {
            db_id: m.db_id.clone(),
            image: format!("{}x{}", m.camera.width, m.camera.height),
            descriptors: format!("{:?}/{}/{}", f.desc_encoding, f.desc_dim, f.global_dim),
            build: geoloc_ipc_types::BUILD_ID.to_string(),
        }
    }

    fn verifier(&self) -> Result<AttributeVerifier, IpcError> {
        let kv = |k: &str, v: &str| -> Result<(AttributeKey, AttributeValue), IpcError> {
            Ok((
                AttributeKey::try_from(k).map_err(|e| err("attribute key", e))?,
                AttributeValue::try_from(v).map_err(|e| err("attribute value", e))?,
            ))
        };
        let mut a = AttributeVerifier::new();
        for (k, v) in [
            kv(attr::DB_ID, &self.db_id)?,
            kv(attr::IMAGE, &self.image)?,
            kv(attr::DESCRIPTORS, &self.descriptors)?,
            kv(attr::BUILD, &self.build)?,
        ] {
            a = a.require(&k, &v).map_err(|e| err("attribute", e))?;
        }
        Ok(a)
    }
}

fn service_name(s: &str) -> Result<ServiceName, IpcError> {
    ServiceName::new(s).map_err(|e| err(format!("service name {s}"), e))
}

/// Opens (or creates) the event service paired with a data service. Every process opens it with
/// these same settings.
pub fn event_service(
    node: &Node<Svc>,
    name: &str,
) -> Result<iceoryx2::service::port_factory::event::PortFactory<Svc>, IpcError> {
    node.service_builder(&service_name(name)?)
        .event()
        .max_notifiers(MAX_NODES)
        .max_listeners(MAX_SUBSCRIBERS + 1)
        .max_nodes(MAX_NODES)
        .event_id_max_value(64)
        .open_or_create()
        .map_err(|e| err(format!("event service {name}"), e))
}

/// A listener woken whenever the data service `name` publishes (its paired event service).
pub fn wake_listener(node: &Node<Svc>, name: &str) -> Result<Listener<Svc>, IpcError> {
    event_service(node, &ServiceNames::event_of(name))?
        .listener_builder()
        .create()
        .map_err(|e| err(format!("listener on {name}"), e))
}

/// A slice publisher that wakes its subscribers.
pub struct Out<H: std::fmt::Debug + ZeroCopySend + 'static> {
    pub publisher: Publisher<Svc, [u8], H>,
    notifier: Notifier<Svc>,
}

/// The notifier that wakes the subscribers of service `name` (its event service).
fn notifier_of(node: &Node<Svc>, name: &str) -> Result<Notifier<Svc>, IpcError> {
    event_service(node, &ServiceNames::event_of(name))?
        .notifier_builder()
        .create()
        .map_err(|e| err(format!("notifier on {name}"), e))
}

/// The subscriber side of a fixed-size service ([`FixedOut`]'s counterpart): poses, fixes, the
/// autopilot's state.
pub struct FixedIn<T: std::fmt::Debug + ZeroCopySend + Copy + 'static> {
    pub subscriber: Subscriber<Svc, T, ()>,
}

impl<T: std::fmt::Debug + ZeroCopySend + Copy + 'static> FixedIn<T> {
    /// Subscribes to service `name`.
    pub fn open(node: &Node<Svc>, name: &str, attrs: &Attrs) -> Result<Self, IpcError> {
        let subscriber = fixed_service::<T>(node, name, attrs)?
            .subscriber_builder()
            .create()
            .map_err(|e| IpcError {
                what: format!("subscriber of {name}"),
                msg: format!("{e:?}"),
            })?;
        Ok(Self { subscriber })
    }

    /// The next message waiting, if any.
    pub fn receive(&self) -> Result<Option<T>, IpcError> {
        match self.subscriber.receive() {
            Ok(s) => Ok(s.map(|s| *s)),
            Err(e) => Err(IpcError {
                what: "receive".into(),
                msg: format!("{e:?}"),
            }),
        }
    }
}

/// A slice subscriber woken by events.
pub struct In<H: std::fmt::Debug + ZeroCopySend + 'static> {
    pub subscriber: Subscriber<Svc, [u8], H>,
    listener: Listener<Svc>,
}

fn slice_service<H: std::fmt::Debug + ZeroCopySend + Default + Copy + 'static>(
    node: &Node<Svc>,
    name: &str,
    attrs: &Attrs,
) -> Result<iceoryx2::service::port_factory::publish_subscribe::PortFactory<Svc, [u8], H>, IpcError>
{
    node.service_builder(&service_name(name)?)
        .publish_subscribe::<[u8]>()
        .user_header::<H>()
        .payload_alignment(Alignment::new(8).ok_or_else(|| err("alignment", "8"))?)
        .enable_safe_overflow(true)
        .subscriber_max_buffer_size(BUFFER)
        .history_size(0)
        .subscriber_max_borrowed_samples(geoloc_ipc_types::max_borrowed(name))
        .max_subscribers(MAX_SUBSCRIBERS)
        .max_publishers(MAX_PUBLISHERS)
        .max_nodes(MAX_NODES)
        .open_or_create_with_attributes(&attrs.verifier()?)
        .map_err(|e| {
            err(
                format!("service {name} (a stage of another database, camera or build is running, or the service is stale)"),
                e,
            )
        })
}

impl<H: std::fmt::Debug + ZeroCopySend + Default + Copy + 'static> Out<H> {
    /// Publisher on `name` for payloads up to `max_len` bytes (grows if needed).
    pub fn open(
        node: &Node<Svc>,
        name: &str,
        attrs: &Attrs,
        max_len: usize,
    ) -> Result<Self, IpcError> {
        let svc = slice_service::<H>(node, name, attrs)?;
        let publisher = svc
            .publisher_builder()
            .initial_max_slice_len(max_len.max(8))
            .allocation_strategy(AllocationStrategy::PowerOfTwo)
            .max_loaned_samples(MAX_LOANS)
            .create()
            .map_err(|e| err(format!("publisher on {name}"), e))?;
        Ok(Self {
            publisher,
            notifier: notifier_of(node, name)?,
        })
    }

    /// Sends `header` with a payload of `len` bytes that `fill` writes directly into the loaned
    /// shared-memory sample (no intermediate buffer), and wakes the subscribers.
    pub fn send_with(
        &self,
        header: H,
        len: usize,
        fill: impl FnOnce(&mut [u8]),
    ) -> Result<(), IpcError> {
        self.try_send_with(len, |b| {
            fill(b);
            Ok::<H, std::convert::Infallible>(header)
        })
        .map(|_| ())
    }

    /// As [`Self::send_with`] with a `fill` that can fail and that returns the header (so that it
    /// can record the time the payload took): on its error nothing is sent (the loan goes back)
    /// and the error is returned inside `Ok`.
    pub fn try_send_with<E>(
        &self,
        len: usize,
        fill: impl FnOnce(&mut [u8]) -> Result<H, E>,
    ) -> Result<Result<(), E>, IpcError> {
        let mut s = self
            .publisher
            .loan_slice_uninit(len)
            .map_err(|e| err("loan", e))?;
        // Zeroed first (uninitialised bytes must not be read), then filled in place.
        for b in s.payload_mut() {
            b.write(0);
        }
        // SAFETY: every byte was initialised just above.
        let mut s = unsafe { s.assume_init() };
        match fill(s.payload_mut()) {
            Ok(h) => *s.user_header_mut() = h,
            Err(e) => return Ok(Err(e)),
        }
        s.send().map_err(|e| err("send", e))?;
        self.notifier.notify().map_err(|e| err("notify", e))?;
        Ok(Ok(()))
    }

    /// Sends `header` with `payload` (written once into shared memory) and wakes the subscribers.
    pub fn send(&self, header: H, payload: &[u8]) -> Result<(), IpcError> {
        let mut s = self
            .publisher
            .loan_slice_uninit(payload.len())
            .map_err(|e| err("loan", e))?;
        *s.user_header_mut() = header;
        let s = s.write_from_slice(payload);
        s.send().map_err(|e| err("send", e))?;
        self.notifier.notify().map_err(|e| err("notify", e))?;
        Ok(())
    }
}

impl<H: std::fmt::Debug + ZeroCopySend + Default + Copy + 'static> In<H> {
    /// Subscriber on `name`.
    pub fn open(node: &Node<Svc>, name: &str, attrs: &Attrs) -> Result<Self, IpcError> {
        let svc = slice_service::<H>(node, name, attrs)?;
        let subscriber = svc
            .subscriber_builder()
            .create()
            .map_err(|e| err(format!("subscriber on {name}"), e))?;
        let listener = wake_listener(node, name)?;
        Ok(Self {
            subscriber,
            listener,
        })
    }

    /// Waits for a wake-up (at most `timeout`; `poll` spins instead). `false` on shutdown only: a
    /// wait cut short by a signal (EINTR, e.g. after SIGSTOP/SIGCONT) is a spurious wake-up.
    pub fn wait(&self, node: &Node<Svc>, timeout: Duration, poll: bool) -> bool {
        if stop_requested(node, Duration::ZERO) {
            return false;
        }
        if poll {
            std::thread::yield_now();
            return true;
        }
        let _ = self.listener.timed_wait(|_| {}, timeout);
        !stop_requested(node, Duration::ZERO)
    }
}

/// Sleeps on the node for up to `timeout`; `true` when a termination (SIGTERM or SIGINT) was
/// requested. A sleep interrupted by another signal (EINTR: a process stopped and continued, a
/// debugger) is not a termination request and returns `false` early.
pub fn stop_requested(node: &Node<Svc>, timeout: Duration) -> bool {
    matches!(
        node.wait(timeout),
        Err(iceoryx2::node::NodeWaitFailure::TerminationRequest)
    )
}

/// A fixed-size message service (poses, autopilot state): a restarting subscriber first receives
/// the newest 32 messages. Every process opens it with these same settings.
pub fn fixed_service<T: std::fmt::Debug + ZeroCopySend + 'static>(
    node: &Node<Svc>,
    name: &str,
    attrs: &Attrs,
) -> Result<iceoryx2::service::port_factory::publish_subscribe::PortFactory<Svc, T, ()>, IpcError> {
    node.service_builder(&service_name(name)?)
        .publish_subscribe::<T>()
        .enable_safe_overflow(true)
        .subscriber_max_buffer_size(64)
        .history_size(32)
        .subscriber_max_borrowed_samples(2)
        .max_subscribers(MAX_SUBSCRIBERS + 2)
        .max_publishers(MAX_PUBLISHERS)
        .max_nodes(MAX_NODES)
        .open_or_create_with_attributes(&attrs.verifier()?)
        .map_err(|e| err(format!("service {name}"), e))
}

/// The fixed-size pose service (pnp publishes; the sink, the capture's flow control and any other
/// program subscribe). A restarted sink first receives the newest 32 poses, so a sink crash loses
/// no fix that was published while it was down.
pub fn pose_service(
    node: &Node<Svc>,
    name: &str,
    attrs: &Attrs,
) -> Result<
    iceoryx2::service::port_factory::publish_subscribe::PortFactory<
        Svc,
        geoloc_ipc_types::PoseMsg,
        (),
    >,
    IpcError,
> {
    fixed_service::<geoloc_ipc_types::PoseMsg>(node, name, attrs)
}

/// A publisher of fixed-size messages that wakes its subscribers.
pub struct FixedOut<T: std::fmt::Debug + ZeroCopySend + Copy + 'static> {
    publisher: Publisher<Svc, T, ()>,
    notifier: Notifier<Svc>,
}

impl<T: std::fmt::Debug + ZeroCopySend + Copy + 'static> FixedOut<T> {
    /// Publisher on the fixed-size service `name`.
    pub fn open(node: &Node<Svc>, name: &str, attrs: &Attrs) -> Result<Self, IpcError> {
        let publisher = fixed_service::<T>(node, name, attrs)?
            .publisher_builder()
            .max_loaned_samples(MAX_LOANS)
            .create()
            .map_err(|e| err(format!("publisher on {name}"), e))?;
        Ok(Self {
            publisher,
            notifier: notifier_of(node, name)?,
        })
    }

    /// Sends one message and wakes the subscribers.
    pub fn send(&self, msg: T) -> Result<(), IpcError> {
        self.publisher.send_copy(msg).map_err(|e| err("send", e))?;
        self.notifier.notify().map_err(|e| err("notify", e))?;
        Ok(())
    }
}

/// The pose publisher.
pub type PoseOut = FixedOut<geoloc_ipc_types::PoseMsg>;

/// Removes the resources of dead nodes of an instance with iceoryx2's own mechanism (never by
/// deleting files). Returns how many dead nodes were cleaned.
pub fn cleanup_dead_nodes(instance: &str) -> Result<usize, IpcError> {
    let cfg = iox_config(instance)?;
    let mut dead = Vec::new();
    Node::<Svc>::list(&cfg, |state| {
        if let NodeState::Dead(d) = state {
            dead.push(d);
        }
        CallbackProgression::Continue
    })
    .map_err(|e| err("listing nodes", e))?;
    let n = dead.len();
    for d in dead {
        let _ = d.try_remove_stale_resources();
    }
    Ok(n)
}

/// Nodes of an instance that are alive.
pub fn alive_nodes(instance: &str) -> Result<usize, IpcError> {
    Ok(alive_node_names(instance)?.len())
}

/// The living nodes of an instance as "name (pid N)".
pub fn alive_node_names(instance: &str) -> Result<Vec<String>, IpcError> {
    let cfg = iox_config(instance)?;
    let mut v = Vec::new();
    Node::<Svc>::list(&cfg, |state| {
        if let NodeState::Alive(a) = state {
            v.push(match a.details() {
                Some(d) => format!("{} (pid {})", d.name(), d.process_id().value()),
                None => "a node without details".into(),
            });
        }
        CallbackProgression::Continue
    })
    .map_err(|e| err("listing nodes", e))?;
    Ok(v)
}

/// The iceoryx2 services of an instance that still exist, as "name (pattern): N nodes alive,
/// M dead": what to look at when [`leftover_files`] is not empty after every process ended (a
/// service no node is registered at any more cannot be cleaned through a dead node).
pub fn leftover_services(instance: &str) -> Vec<String> {
    let Ok(cfg) = iox_config(instance) else {
        return Vec::new();
    };
    let mut v = Vec::new();
    let _ = <Svc as iceoryx2::service::Service>::list(&cfg, |s| {
        let (mut alive, mut dead) = (0, 0);
        if let Some(d) = &s.dynamic_details {
            for n in &d.nodes {
                match n {
                    NodeState::Alive(_) => alive += 1,
                    _ => dead += 1,
                }
            }
        }
        v.push(format!(
            "{} ({:?}): {alive} nodes alive, {dead} not{}",
            s.static_details.name(),
            s.static_details.messaging_pattern(),
            if s.dynamic_details.is_none() {
                " (no dynamic config)"
            } else {
                ""
            }
        ));
        CallbackProgression::Continue
    });
    v
}

/// Files that iceoryx2 resources of an instance left in `/dev/shm` and `/tmp/iceoryx2` (none once
/// every node has shut down or was cleaned up), except the prefix's 16-byte global management
/// segment, which is iceoryx2's own and shared by all nodes of the prefix by design.
pub fn leftover_files(instance: &str) -> Vec<String> {
    let needle = format!("geoloc_{instance}_");
    let mut left = Vec::new();
    for dir in [
        "/dev/shm",
        "/tmp/iceoryx2",
        "/tmp/iceoryx2/services",
        "/tmp/iceoryx2/nodes",
    ] {
        if let Ok(rd) = std::fs::read_dir(dir) {
            for e in rd.flatten() {
                let n = e.file_name().to_string_lossy().to_string();
                if n.contains(&needle) && !n.ends_with("global_mgmt") {
                    left.push(format!("{dir}/{n}"));
                }
            }
        }
    }
    left
}

/// Marks every open descriptor of this process above stderr close-on-exec. iceoryx2 opens its
/// node, lock and shared-memory files without `O_CLOEXEC`, so without this a child process
/// inherits them (and with them the parent node's liveness lock and shared memory). Call before
/// spawning processes from a process that has a node.
pub fn close_on_exec_all() {
    let Ok(rd) = std::fs::read_dir("/proc/self/fd") else {
        return;
    };
    let fds: Vec<i32> = rd
        .flatten()
        .filter_map(|e| e.file_name().to_string_lossy().parse().ok())
        .filter(|&fd| fd > 2)
        .collect();
    for fd in fds {
        let _ = nix::fcntl::fcntl(
            fd,
            nix::fcntl::FcntlArg::F_SETFD(nix::fcntl::FdFlag::FD_CLOEXEC),
        );
    }
}

/// Monotonic clock in nanoseconds (the same clock in every process).
pub fn now_ns() -> u64 {
    nix::time::clock_gettime(nix::time::ClockId::CLOCK_MONOTONIC)
        .map(|t| t.tv_sec() as u64 * 1_000_000_000 + t.tv_nsec() as u64)
        .unwrap_or(0)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn leftovers_name_the_files_and_services_of_an_instance_until_its_nodes_end() {
        let instance = format!("leftover_test_{}", std::process::id());
        assert!(leftover_files(&instance).is_empty());
        {
            let node = node(&instance, "probe").expect("node");
            let attrs = Attrs {
                db_id: "db".into(),
                image: "1x1".into(),
                descriptors: "none".into(),
                build: "test".into(),
            };
            let _out = PoseOut::open(&node, "fixes", &attrs).expect("publisher");
            assert!(!leftover_files(&instance).is_empty());
            let services = leftover_services(&instance);
            assert_eq!(services.len(), 2, "{services:?}");
            assert!(
                services
                    .iter()
                    .all(|s| s.contains(": 1 nodes alive, 0 not")),
                "{services:?}"
            );
            assert!(
                services.iter().any(|s| s.contains("PublishSubscribe")),
                "{services:?}"
            );
            assert!(services.iter().any(|s| s.contains("Event")), "{services:?}");
        }
        assert!(
            leftover_files(&instance).is_empty(),
            "{:?}",
            leftover_files(&instance)
        );
        assert!(leftover_services(&instance).is_empty());
    }
}
