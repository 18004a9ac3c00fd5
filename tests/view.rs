//! The live view (`geoloc launch --view`) in a real browser: headless Chromium, driven over the
//! DevTools protocol, opens the page while a short real-time pipeline runs and sees new fixes
//! arrive, the MAVLink bridge's health and filtered position, no console error, and at the end
//! every accepted fix drawn where poses.csv puts it.

use std::net::{TcpListener, TcpStream};
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

use geoloc_db_builder::simulate::FlightOptions;
use geoloc_tests::cdp::Browser;
use geoloc_tests::*;

/// A loopback port nobody listens on now.
fn free_port() -> u16 {
    TcpListener::bind("127.0.0.1:0")
        .and_then(|l| l.local_addr())
        .map(|a| a.port())
        .expect("a free port")
}

/// The whole answer to one raw HTTP request.
fn http(port: u16, request: &str) -> String {
    use std::io::{Read, Write};
    let mut c = TcpStream::connect(("127.0.0.1", port)).expect("connect");
    c.set_read_timeout(Some(Duration::from_secs(10)))
        .expect("timeout");
    c.write_all(request.as_bytes()).expect("request");
    let mut out = Vec::new();
    let _ = c.read_to_end(&mut out);
    String::from_utf8_lossy(&out).to_string()
}

#[test]
fn the_live_view_shows_fixes_as_they_arrive_in_a_browser() {
    let Some(browser) = chromium() else { return };
    let tmp = tempfile::tempdir().expect("tmp");
    small_db_and_flight(
        tmp.path(),
        FlightOptions {
            frames: 20,
            ..Default::default()
        },
    );
    let instance = format!("view{}", std::process::id());
    let cfg = pipeline_config(
        tmp.path(),
        &instance,
        "mode = \"realtime\"\nrate_hz = 2.0\ntracking = true",
        "",
    );
    // The bridge sends into a port nobody reads: it runs, fuses and reports its health all the same.
    let mut text = std::fs::read_to_string(&cfg).expect("config");
    text.push_str(&format!(
        "[stages.mavlink]\n\n[mavlink]\nendpoint = \"udpout:127.0.0.1:{}\"\nautopilot = \"ardupilot\"\n\
         output = \"gps_input\"\nattitude_check_deg = 0.0\nbaro_check_m = 0.0\n",
        free_port()
    ));
    std::fs::write(&cfg, text).expect("config");
    let port = free_port();
    let mut launch = Command::new(geoloc_bin())
        .args(["launch", "--config", s(&cfg), "--view"])
        .arg(format!("127.0.0.1:{port}"))
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .expect("geoloc launch");
    let t = Instant::now();
    while TcpStream::connect(("127.0.0.1", port)).is_err() {
        assert!(
            t.elapsed() < Duration::from_secs(90),
            "the view never listened"
        );
        assert!(
            launch.try_wait().expect("wait").is_none(),
            "the launch ended first"
        );
        std::thread::sleep(Duration::from_millis(50));
    }

    // What the server refuses: another method, a name that is not this machine's, another path.
    let post = http(port, "POST / HTTP/1.1\r\nHost: 127.0.0.1\r\n\r\n");
    assert!(post.starts_with("HTTP/1.1 405"), "{post}");
    let rebind = http(port, "GET / HTTP/1.1\r\nHost: evil.example\r\n\r\n");
    assert!(rebind.starts_with("HTTP/1.1 403"), "{rebind}");
    let other = http(port, "GET /etc/passwd HTTP/1.1\r\nHost: localhost\r\n\r\n");
    assert!(other.starts_with("HTTP/1.1 404"), "{other}");
    let garbage = http(port, "\x01\x02 nonsense\r\n\r\n");
    assert!(garbage.starts_with("HTTP/1.1 400"), "{garbage}");

    let mut page = Browser::open(&browser, &format!("http://127.0.0.1:{port}/"));
    // Counts of fixes that arrived while the page was open, polled while the pipeline runs.
    let mut seen: Vec<u64> = Vec::new();
    let mut bridge_seen = false;
    let mut filtered_seen = false;
    let ended_at = loop {
        if launch.try_wait().expect("wait").is_some() {
            break page.events.len();
        }
        assert!(
            t.elapsed() < Duration::from_secs(180),
            "the pipeline did not end"
        );
        let v = page.eval(
            "[document.querySelectorAll('.live-fix[data-live=\"1\"]').length, \
              document.getElementById('health').dataset.health || '', \
              document.querySelectorAll('#live-filtered .filtered').length]",
        );
        let n = v[0].as_u64().unwrap_or(0);
        if seen.last() != Some(&n) {
            seen.push(n);
        }
        bridge_seen |= v[1] == "active";
        filtered_seen |= v[2].as_u64().unwrap_or(0) > 0;
        std::thread::sleep(Duration::from_millis(300));
    };
    let o = launch.wait_with_output().expect("launch output");
    let said = format!(
        "{}{}",
        String::from_utf8_lossy(&o.stdout),
        String::from_utf8_lossy(&o.stderr)
    );
    assert!(o.status.success(), "{said}");
    assert!(
        seen.len() >= 4 && seen.windows(2).all(|w| w[0] < w[1]),
        "new fixes appeared on the open page as they came, in several steps: {seen:?}"
    );
    assert!(
        bridge_seen,
        "the page showed the bridge's health as active: {said}"
    );
    assert!(
        filtered_seen,
        "the page drew the bridge's filtered position"
    );
    // Running, the page logged no error at all; after the view stopped, only its stream's
    // reconnection attempts.
    let during = page.errors(0..ended_at, |_| false);
    assert!(
        during.is_empty(),
        "console errors while running: {during:?}"
    );
    let after = page.errors(ended_at..usize::MAX, |e| e.contains("/events"));
    assert!(after.is_empty(), "console errors after the end: {after:?}");

    // Every accepted fix of the run is on the page (the history and the live ones), where
    // poses.csv puts it.
    let (expected, map_width) =
        fix_pixels(&tmp.path().join("db"), &tmp.path().join("out/poses.csv"));
    assert!(
        expected.len() >= 15,
        "the easy flight localizes: {} fixes",
        expected.len()
    );
    let drawn = page.eval(
        "Array.from(document.querySelectorAll('#live-fixes circle.fix')).map(c => \
         [c.dataset.image, Number(c.getAttribute('cx')), Number(c.getAttribute('cy'))])",
    );
    let drawn = drawn.as_array().expect("marks");
    assert_eq!(drawn.len(), expected.len(), "{drawn:?}");
    for (name, x, y) in &expected {
        let m = drawn
            .iter()
            .find(|d| d[0] == name.as_str())
            .unwrap_or_else(|| panic!("{name} is not on the page"));
        let (dx, dy) = (
            m[1].as_f64().unwrap_or(f64::NAN) - x,
            m[2].as_f64().unwrap_or(f64::NAN) - y,
        );
        assert!(dx.hypot(dy) < 0.5, "{name} drawn {dx:.2}, {dy:.2} px off");
    }
    // The map as the browser laid it out: the width the marks were placed for.
    let width = page.eval("document.getElementById('map').getBoundingClientRect().width");
    assert_eq!(
        width.as_f64(),
        Some(map_width as f64),
        "the map's rendered width"
    );
    let shot = tmp.path().join("live.png");
    page.screenshot(&shot);
    assert_not_blank(&shot);
    assert_fixes_drawn(&shot, &expected, map_width);
}

#[test]
fn the_view_refuses_a_busy_or_bad_address_before_anything_starts() {
    let tmp = tempfile::tempdir().expect("tmp");
    let cfg = pipeline_config(tmp.path(), "viewbad", "", "");
    let busy = TcpListener::bind("127.0.0.1:0").expect("bind");
    let addr = busy.local_addr().expect("addr").to_string();
    // No database is needed to refuse: the address is checked with the config.
    let o = geoloc(&["launch", "--config", s(&cfg), "--view", &addr]);
    let err = String::from_utf8_lossy(&o.stderr);
    assert_eq!(o.status.code(), Some(2), "{err}");
    assert!(err.contains(&format!("cannot listen on {addr}")), "{err}");
    let o = geoloc(&["launch", "--config", s(&cfg), "--view", "localhost"]);
    assert_eq!(o.status.code(), Some(2));
    let mut text = std::fs::read_to_string(&cfg).expect("config");
    text.push_str("[view]\nlisten = \"0.0.0.0\"\n");
    std::fs::write(&cfg, text).expect("config");
    let o = geoloc(&["launch", "--config", s(&cfg)]);
    let err = String::from_utf8_lossy(&o.stderr);
    assert_eq!(o.status.code(), Some(2), "{err}");
    assert!(err.contains("[view] listen"), "{err}");
}
