//! Headless Chromium driven over the DevTools protocol on a pipe (`--remote-debugging-pipe`: fd 3
//! carries commands to the browser, fd 4 its answers, each a JSON text ended by NUL): a page opened,
//! scripts evaluated in it while it runs (a live page, which `--dump-dom` and `--screenshot` cannot
//! wait for), screenshots, and every console message and uncaught exception it produced.

use std::fs::File;
use std::io::{BufRead, BufReader, Write};
use std::os::fd::{AsRawFd, OwnedFd};
use std::os::unix::process::CommandExt;
use std::path::Path;
use std::process::{Child, Command, Stdio};
use std::sync::mpsc::{channel, Receiver};
use std::time::Duration;

use base64::Engine as _;
use serde_json::{json, Value};

/// A browser with one page.
pub struct Browser {
    child: Child,
    to: File,
    from: Receiver<Value>,
    session: String,
    next_id: u64,
    /// Every event the page sent so far (console, exceptions, log entries), in order.
    pub events: Vec<Value>,
    _profile: tempfile::TempDir,
}

/// How long one protocol call may take.
const CALL_TIMEOUT: Duration = Duration::from_secs(60);

/// In the child: `r` as fd 3 and `w` as fd 4, both inherited (each is first copied above 10, so
/// that neither is overwritten by the other's move; dup2 clears close-on-exec).
fn onto_3_and_4(r: i32, w: i32) -> std::io::Result<()> {
    use nix::fcntl::{fcntl, FcntlArg};
    let r = fcntl(r, FcntlArg::F_DUPFD_CLOEXEC(10))?;
    let w = fcntl(w, FcntlArg::F_DUPFD_CLOEXEC(10))?;
    nix::unistd::dup2(r, 3)?;
    nix::unistd::dup2(w, 4)?;
    Ok(())
}

impl Browser {
    /// Starts `browser` headless, opens `url` in a page of its own and enables its console.
    pub fn open(browser: &Path, url: &str) -> Browser {
        let profile = tempfile::tempdir().expect("profile");
        let (cmd_r, cmd_w): (OwnedFd, OwnedFd) =
            nix::unistd::pipe2(nix::fcntl::OFlag::O_CLOEXEC).expect("pipe");
        let (ans_r, ans_w): (OwnedFd, OwnedFd) =
            nix::unistd::pipe2(nix::fcntl::OFlag::O_CLOEXEC).expect("pipe");
        let (r, w) = (cmd_r.as_raw_fd(), ans_w.as_raw_fd());
        let mut cmd = Command::new(browser);
        cmd.args([
            "--headless",
            "--no-sandbox",
            "--disable-gpu",
            "--hide-scrollbars",
            "--no-first-run",
            "--window-size=1400,1200",
            "--remote-debugging-pipe",
        ])
        .arg(format!("--user-data-dir={}", profile.path().display()))
        .arg("about:blank")
        .stdin(Stdio::null())
        .stdout(Stdio::null())
        .stderr(Stdio::null());
        // SAFETY: between fork and exec only async-signal-safe calls (dup2, fcntl) on fds this
        // process owns.
        unsafe {
            cmd.pre_exec(move || onto_3_and_4(r, w));
        }
        let child = cmd.spawn().expect("chromium starts");
        drop(cmd_r);
        drop(ans_w);
        let (tx, rx) = channel();
        std::thread::spawn(move || {
            let mut rd = BufReader::new(File::from(ans_r));
            loop {
                let mut msg = Vec::new();
                match rd.read_until(0, &mut msg) {
                    Ok(0) | Err(_) => return,
                    Ok(_) => {
                        msg.pop();
                        if let Ok(v) = serde_json::from_slice::<Value>(&msg) {
                            if tx.send(v).is_err() {
                                return;
                            }
                        }
                    }
                }
            }
        });
        let mut b = Browser {
            child,
            to: File::from(cmd_w),
            from: rx,
            session: String::new(),
            next_id: 0,
            events: Vec::new(),
            _profile: profile,
        };
        let target = b.call("Target.createTarget", json!({ "url": "about:blank" }))["targetId"]
            .as_str()
            .expect("target id")
            .to_string();
        b.session = b.call(
            "Target.attachToTarget",
            json!({ "targetId": target, "flatten": true }),
        )["sessionId"]
            .as_str()
            .expect("session id")
            .to_string();
        b.call("Runtime.enable", json!({}));
        b.call("Log.enable", json!({}));
        b.call("Page.navigate", json!({ "url": url }));
        let t = std::time::Instant::now();
        while b.eval("location.href !== 'about:blank' && document.readyState === 'complete'")
            != json!(true)
        {
            assert!(t.elapsed() < CALL_TIMEOUT, "{url} did not load");
            std::thread::sleep(Duration::from_millis(50));
        }
        b
    }

    /// One protocol call (in the page's session once there is one); its result.
    pub fn call(&mut self, method: &str, params: Value) -> Value {
        self.next_id += 1;
        let id = self.next_id;
        let mut msg = json!({ "id": id, "method": method, "params": params });
        if !self.session.is_empty() && !method.starts_with("Target.") {
            msg["sessionId"] = json!(self.session);
        }
        let mut bytes = msg.to_string().into_bytes();
        bytes.push(0);
        self.to.write_all(&bytes).expect("command to chromium");
        let until = std::time::Instant::now() + CALL_TIMEOUT;
        loop {
            let left = until.saturating_duration_since(std::time::Instant::now());
            let v = self
                .from
                .recv_timeout(left)
                .unwrap_or_else(|e| panic!("chromium did not answer {method}: {e}"));
            if v["id"].as_u64() == Some(id) {
                assert!(v.get("error").is_none(), "{method}: {v}");
                return v["result"].clone();
            }
            if v.get("method").is_some() {
                self.events.push(v);
            }
        }
    }

    /// The value of a script expression in the page.
    pub fn eval(&mut self, expr: &str) -> Value {
        let r = self.call(
            "Runtime.evaluate",
            json!({ "expression": expr, "returnByValue": true }),
        );
        assert!(r.get("exceptionDetails").is_none(), "{expr}: {r}");
        r["result"]["value"].clone()
    }

    /// A PNG screenshot of the page's viewport.
    pub fn screenshot(&mut self, out: &Path) {
        let r = self.call("Page.captureScreenshot", json!({ "format": "png" }));
        let png = base64::engine::general_purpose::STANDARD
            .decode(r["data"].as_str().expect("screenshot data"))
            .expect("base64");
        std::fs::write(out, png).expect("screenshot written");
    }

    /// The errors among `events[range]`: uncaught exceptions, console errors, error log entries
    /// (`allow` filters out those a test expects, by their text).
    pub fn errors(
        &self,
        range: std::ops::Range<usize>,
        allow: impl Fn(&str) -> bool,
    ) -> Vec<String> {
        let end = range.end.min(self.events.len());
        self.events[range.start.min(end)..end]
            .iter()
            .filter_map(|e| {
                let p = &e["params"];
                let text = match e["method"].as_str()? {
                    "Runtime.exceptionThrown" => p["exceptionDetails"].to_string(),
                    "Runtime.consoleAPICalled" if p["type"] == "error" => p["args"].to_string(),
                    "Log.entryAdded" if p["entry"]["level"] == "error" => p["entry"].to_string(),
                    _ => return None,
                };
                (!allow(&text)).then_some(text)
            })
            .collect()
    }
}

impl Drop for Browser {
    fn drop(&mut self) {
        let mut bytes = json!({ "id": 0, "method": "Browser.close" })
            .to_string()
            .into_bytes();
        bytes.push(0);
        let _ = self.to.write_all(&bytes);
        for _ in 0..50 {
            if let Ok(Some(_)) = self.child.try_wait() {
                return;
            }
            std::thread::sleep(Duration::from_millis(100));
        }
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}
