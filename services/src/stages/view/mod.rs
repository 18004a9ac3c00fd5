//! Process "view": the live map view for field tests (`geoloc launch --view 127.0.0.1:8080`). A
//! read-only subscriber of the sink's `fixes` and the bridge's `autopilot` services that serves the
//! run report's page (core's `report::live_page`) with each fix drawn as it arrives (server-sent
//! events, `http.rs`), the bridge's filtered position and health, and the per-stage latency of the
//! latest frames. It publishes nothing and never blocks a publisher (iceoryx2's safe overflow on
//! its subscriptions, bounded queues to the browsers), so the pipeline runs as fast with it as
//! without; a slow browser only loses its own connection.

mod http;

use std::collections::VecDeque;
use std::net::TcpListener;
use std::sync::Arc;
use std::time::{Duration, Instant};

use geoloc_core::export::lookup_truth;
use geoloc_core::geodesy::{EnuFrame, Geodetic};
use geoloc_core::queryset::QuerySet;
use geoloc_core::report::{live_page, percentiles, MapFrame, ReportExtras};
use geoloc_ipc_types::{AutopilotMsg, PoseMsg, Stage, GNSS_STATES, HEALTH_STATES};
use serde_json::json;

use crate::ipc::now_ns;
use crate::ipc::FixedIn;
use crate::runtime::{Ctx, StageError};

/// The environment variable through which the launcher gives the view its address (`--view`),
/// over the config's `[view] listen`.
pub const LISTEN_ENV: &str = "GEOLOC_VIEW_LISTEN";

/// Frames the per-stage latency on the page is taken over (the newest).
const LATENCY_WINDOW: usize = 100;
/// How often the health line is sent.
const HEALTH_EVERY: Duration = Duration::from_millis(500);
/// The bridge counts as heard while its newest state is at most this old.
const BRIDGE_SILENT_NS: u64 = 3_000_000_000;

/// Runs the live view until shutdown.
pub fn view_stage(mut ctx: Ctx) -> Result<(), StageError> {
    let section = ctx.cfg.view.clone();
    let listen = std::env::var(LISTEN_ENV)
        .ok()
        .or_else(|| section.as_ref().map(|v| v.listen.clone()))
        .ok_or_else(|| {
            StageError::Config(format!(
                "the view needs [view] listen in the config or {LISTEN_ENV} (geoloc launch --view)"
            ))
        })?;
    let addr: std::net::SocketAddr = listen.parse().map_err(|_| {
        StageError::Config(format!(
            "view address {listen:?}: not an address and port such as 127.0.0.1:8080"
        ))
    })?;
    let max_clients = section.map_or(4, |v| v.max_clients);
    let qs = crate::source::source_set(&ctx.cfg)?;
    let extras = ReportExtras {
        title: format!("geoloc live view: {}", ctx.cfg.pipeline.instance),
        notes: vec![
            format!(
                "Database {} ({}), source {}.",
                ctx.cfg.resolve(&ctx.cfg.pipeline.db).display(),
                ctx.db.manifest.db_id,
                ctx.cfg.resolve(&ctx.cfg.pipeline.source).display()
            ),
            "Fixes appear as the pipeline publishes them; cyan: the MAVLink bridge's filtered position (what the autopilot is sent).".into(),
        ],
        ..ReportExtras::default()
    };
    let page = live_page(&ctx.db, &extras)?;
    let listener = TcpListener::bind(addr)
        .map_err(|e| StageError::Config(format!("view: cannot listen on {addr}: {e}")))?;
    let hub = Arc::new(http::Hub::default());
    http::serve(listener, hub.clone(), page.html, max_clients)
        .map_err(|e| StageError::Io(format!("view server thread: {e}")))?;
    tracing::info!(stage = "view", "live view on http://{addr}/");

    let fixes: FixedIn<PoseMsg> = FixedIn::open(&ctx.node, &ctx.names.fixes, &ctx.attrs)?;
    let wake = crate::ipc::wake_listener(&ctx.node, &ctx.names.fixes)?;
    let autopilot: FixedIn<AutopilotMsg> =
        FixedIn::open(&ctx.node, &ctx.names.autopilot, &ctx.attrs)?;
    let mut view = View {
        frame: EnuFrame::new(ctx.db.manifest.origin),
        map: page.map,
        qs,
        window: VecDeque::new(),
    };
    let mut bridge: Option<AutopilotMsg> = None;
    let mut next_health = Instant::now();
    let mut shown = 0u64;
    while ctx.next_turn(&wake, Duration::from_millis(100))? {
        while let Some(m) = fixes.receive()? {
            hub.fix(view.fix_event(&m));
            shown += 1;
        }
        while let Some(a) = autopilot.receive()? {
            bridge = Some(a);
        }
        if Instant::now() >= next_health {
            hub.health(view.health_event(bridge.as_ref(), now_ns()));
            next_health = Instant::now() + HEALTH_EVERY;
        }
    }
    tracing::info!(
        stage = "view",
        "{shown} fixes shown; {} events sent to browsers ({} connected at the end), {} let go for falling behind",
        hub.sent.load(std::sync::atomic::Ordering::Relaxed),
        hub.clients(),
        hub.slow_clients.load(std::sync::atomic::Ordering::Relaxed)
    );
    Ok(())
}

/// What the page needs to place marks, name frames and sum up latency.
struct View {
    frame: EnuFrame,
    map: MapFrame,
    qs: QuerySet,
    /// Per-stage milliseconds of the newest frames (in [`Stage::ALL`] order, then capture to pose).
    window: VecDeque<[f64; 7]>,
}

impl View {
    /// The `fix` event's JSON object of a fix, without its opening brace (see [`http::Hub::fix`]).
    fn fix_event(&mut self, m: &PoseMsg) -> String {
        let h = &m.header;
        let image = crate::source::frame_name(&self.qs, h.image_index as usize);
        let status = crate::payload::pose_status(m).to_string();
        let ok = status == "ok";
        let latency_ms =
            h.stage_end_ns[Stage::Pnp as usize].saturating_sub(h.capture_ns) as f64 / 1e6;
        let mut times = [0.0; 7];
        for (k, s) in Stage::ALL.into_iter().enumerate() {
            times[k] = h.stage_ns(s).map_or(0.0, |n| n as f64 / 1e6);
        }
        times[6] = latency_ms;
        if self.window.len() >= LATENCY_WINDOW {
            self.window.pop_front();
        }
        self.window.push_back(times);
        let names = Stage::ALL.map(Stage::name);
        let stages: Vec<serde_json::Value> = names
            .iter()
            .chain(["capture to pose"].iter())
            .enumerate()
            .filter_map(|(k, name)| {
                let p = percentiles(self.window.iter().map(|t| t[k]).collect())?;
                Some(json!([name, p[0], p[1], p[3]]))
            })
            .collect();
        let truth = lookup_truth(&self.qs.truth, &image).map(|t| Geodetic {
            lat_deg: t.lat,
            lon_deg: t.lon,
            alt_m: t.alt_m,
        });
        let (tx, ty) = truth.map_or((None, None), |g| {
            let (x, y) = self.map.px(self.frame.to_enu(g));
            (Some(x), Some(y))
        });
        let (x, y) = self.map.px(m.enu);
        let err_h = truth.filter(|_| ok).map(|g| {
            let e = self.frame.to_enu(g);
            (m.enu[0] - e[0]).hypot(m.enu[1] - e[1])
        });
        let finite = |v: f64| v.is_finite().then_some(v);
        let v = json!({
            "seq": h.sequence,
            "image": image,
            "status": status,
            "x": ok.then_some(x),
            "y": ok.then_some(y),
            "r": finite(m.sigma_h_m / self.map.m_per_px).filter(|_| ok),
            "lat": ok.then_some(m.lat_deg),
            "lon": ok.then_some(m.lon_deg),
            "alt": ok.then_some(m.alt_m),
            "sigma_h": finite(m.sigma_h_m).filter(|_| ok),
            "sigma_v": finite(m.sigma_v_m).filter(|_| ok),
            "inliers": ok.then_some(m.inliers),
            "latency_ms": latency_ms,
            "tx": tx,
            "ty": ty,
            "err_h": err_h,
            "stages": stages,
        });
        let s = v.to_string();
        s.strip_prefix('{').map(str::to_string).unwrap_or(s)
    }

    /// The `health` event: the bridge's state when it is heard, its filtered position.
    fn health_event(&self, bridge: Option<&AutopilotMsg>, now: u64) -> String {
        let Some(a) = bridge.filter(|a| now.saturating_sub(a.stamp_ns) <= BRIDGE_SILENT_NS) else {
            return json!({ "bridge": false, "health": "no_bridge" }).to_string();
        };
        let filtered = (a.filter_ok == 1).then(|| {
            let (x, y) = self.map.px(a.filtered_enu);
            let g = self.frame.to_geodetic(a.filtered_enu);
            json!({
                "x": x,
                "y": y,
                "r": a.filtered_sigma_h_m / self.map.m_per_px,
                "sigma_h": a.filtered_sigma_h_m,
                "lat": g.lat_deg,
                "lon": g.lon_deg,
            })
        });
        json!({
            "bridge": true,
            "health": HEALTH_STATES.get(a.health as usize).copied().unwrap_or("unknown"),
            "link_up": a.link_up == 1,
            "messages": a.messages,
            "bad_frames": a.bad_frames,
            "gnss": GNSS_STATES.get(a.gnss_state as usize).copied().unwrap_or("unknown"),
            "gnss_offset_m": (a.gnss_state != 0).then_some(a.gnss_offset_m),
            "filtered": filtered,
        })
        .to_string()
    }
}
