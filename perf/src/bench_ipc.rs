//! IPC cost per hop for one 640x480 RGB frame between two processes: iceoryx2 shared memory
//! (publish a loaned slice, the peer reads it in place) against a Unix socket that copies the bytes,
//! both as ping-pong round trips (one hop = half a round trip), plus a plain in-process memcpy.
//!
//! `cargo run --release -p geoloc-perf --bin bench-ipc -- [--frames 2000]`

use std::io::{Read, Write};
use std::os::unix::net::UnixStream;
use std::process::Command;
use std::time::{Duration, Instant};

use geoloc_ipc_types::FrameMeta;
use geoloc_services::ipc::{node, Attrs, In, Out};

const W: usize = 640;
const H: usize = 480;
const BYTES: usize = W * H * 3;

fn attrs() -> Attrs {
    Attrs {
        db_id: "bench".into(),
        image: format!("{W}x{H}"),
        descriptors: "-".into(),
        build: geoloc_ipc_types::BUILD_ID.into(),
    }
}

fn arg(name: &str) -> Option<String> {
    let a: Vec<String> = std::env::args().collect();
    a.iter()
        .position(|x| x == name)
        .and_then(|i| a.get(i + 1).cloned())
}

fn percentile(v: &[f64], q: f64) -> f64 {
    geoloc_core::stats::percentile(v, q).unwrap_or(f64::NAN)
}

/// The peer: echoes every frame back (iceoryx2: reads the header and one byte per 4 KiB page, then
/// publishes a small reply; socket: reads all bytes, replies one byte).
fn peer(kind: &str, inst: &str) -> anyhow::Result<()> {
    match kind {
        "iox" => {
            let n = node(inst, "peer")?;
            let input: In<FrameMeta> = In::open(&n, &format!("bench/{inst}/ping"), &attrs())?;
            let out: Out<FrameMeta> = Out::open(&n, &format!("bench/{inst}/pong"), &attrs(), 8)?;
            let mut sum = 0u64;
            while input.wait(&n, Duration::from_millis(100), false) {
                while let Some(s) = input
                    .subscriber
                    .receive()
                    .map_err(|e| anyhow::anyhow!("{e:?}"))?
                {
                    let p = s.payload();
                    sum += p.iter().step_by(4096).map(|&b| b as u64).sum::<u64>();
                    let h = *s.user_header();
                    drop(s);
                    out.send(h, &[0u8; 8])?;
                }
            }
            std::hint::black_box(sum);
        }
        _ => {
            let path = arg("--socket").unwrap_or_default();
            let mut s = UnixStream::connect(path)?;
            let mut buf = vec![0u8; BYTES];
            while s.read_exact(&mut buf).is_ok() {
                s.write_all(&[buf[BYTES / 2]])?;
            }
        }
    }
    Ok(())
}

fn main() -> anyhow::Result<()> {
    if let Some(kind) = arg("--peer") {
        return peer(&kind, &arg("--instance").unwrap_or_default());
    }
    let frames: usize = arg("--frames").and_then(|v| v.parse().ok()).unwrap_or(2000);
    let exe = std::env::current_exe()?;
    let frame: Vec<u8> = (0..BYTES).map(|i| (i * 31 % 251) as u8).collect();
    println!("# bench-ipc: {frames} round trips of a {W}x{H} RGB frame ({BYTES} bytes) between two processes");

    // memcpy baseline.
    let mut dst = vec![0u8; BYTES];
    let t = Instant::now();
    for _ in 0..frames {
        dst.copy_from_slice(std::hint::black_box(&frame));
        std::hint::black_box(&dst);
    }
    let memcpy_us = t.elapsed().as_secs_f64() * 1e6 / frames as f64;

    // iceoryx2 ping-pong.
    let inst = format!("bench{}", std::process::id());
    let n = node(&inst, "main")?;
    let out: Out<FrameMeta> = Out::open(&n, &format!("bench/{inst}/ping"), &attrs(), BYTES)?;
    let input: In<FrameMeta> = In::open(&n, &format!("bench/{inst}/pong"), &attrs())?;
    let mut child = Command::new(&exe)
        .args(["--peer", "iox", "--instance", &inst])
        .spawn()?;
    std::thread::sleep(Duration::from_millis(500));
    let mut iox = Vec::with_capacity(frames);
    for i in 0..frames + 50 {
        let t = Instant::now();
        let h = FrameMeta {
            width: W as u32,
            height: H as u32,
            ..Default::default()
        };
        out.send(h, &frame)?;
        loop {
            if input
                .subscriber
                .receive()
                .map_err(|e| anyhow::anyhow!("{e:?}"))?
                .is_some()
            {
                break;
            }
            input.wait(&n, Duration::from_millis(10), false);
        }
        if i >= 50 {
            iox.push(t.elapsed().as_secs_f64() * 1e6 / 2.0);
        }
    }
    let _ = nix::sys::signal::kill(
        nix::unistd::Pid::from_raw(child.id() as i32),
        nix::sys::signal::Signal::SIGTERM,
    );
    let _ = child.wait();

    // Unix socket ping-pong (the bytes are copied through the kernel twice).
    let path = std::env::temp_dir().join(format!("geoloc-bench-{}.sock", std::process::id()));
    let _ = std::fs::remove_file(&path);
    let listener = std::os::unix::net::UnixListener::bind(&path)?;
    let mut child = Command::new(&exe)
        .args([
            "--peer",
            "sock",
            "--socket",
            path.to_str().unwrap_or_default(),
        ])
        .spawn()?;
    let (mut s, _) = listener.accept()?;
    let mut sock = Vec::with_capacity(frames);
    let mut one = [0u8; 1];
    for i in 0..frames + 50 {
        let t = Instant::now();
        s.write_all(&frame)?;
        s.read_exact(&mut one)?;
        if i >= 50 {
            sock.push(t.elapsed().as_secs_f64() * 1e6 / 2.0);
        }
    }
    drop(s);
    let _ = child.wait();
    let _ = std::fs::remove_file(&path);

    let (i50, i90) = (percentile(&iox, 0.5), percentile(&iox, 0.9));
    let (s50, s90) = (percentile(&sock, 0.5), percentile(&sock, 0.9));
    println!("memcpy of the frame (in process)      {memcpy_us:8.1} us");
    println!("iceoryx2 one-way hop (event wake-up)  {i50:8.1} us median, {i90:8.1} us p90 (includes writing the frame into shared memory once)");
    println!("unix socket one-way hop (copying)     {s50:8.1} us median, {s90:8.1} us p90");
    println!("ratio socket / iceoryx2 (median)      {:8.2}", s50 / i50);
    Ok(())
}
