//! The soak's fault injector: one seeded fault of each kind at a time, and what it saw happen.

use std::path::Path;
use std::time::{Duration, Instant};

use anyhow::{bail, Result};
use geoloc_services::ipc::now_ns;
use nix::sys::signal::{kill, Signal};
use nix::unistd::Pid;

use super::*;

impl Soak {
    pub(super) fn inject(
        &mut self,
        kind: &str,
        rng: &mut fastrand::Rng,
        launch: &mut Launch,
        epoch: &mut u32,
        work: &Path,
    ) -> Result<Fault> {
        let t_ns = now_ns();
        let mut f = Fault {
            kind: kind.into(),
            target: String::new(),
            t_s: secs(t_ns, self.t0_ns),
            t_ns,
            note: String::new(),
            injected: false,
            outage_measured_s: None,
        };
        let sig = |pid: i32, s: Signal| {
            let _ = kill(Pid::from_raw(pid), s);
        };
        if kind == "disk-full" && !self.tmpfs {
            f.note = "no tmpfs for the output (not root): not injected".into();
            return Ok(f);
        }
        f.injected = true;
        match kind {
            "kill-stage" | "hang-stage" | "pause-stage" => {
                let Some((pid, name)) = self.stage_pid(launch, rng, None) else {
                    f.note = "no stage running: not injected".into();
                    f.injected = false;
                    return Ok(f);
                };
                f.target = name;
                match kind {
                    "kill-stage" => sig(pid, Signal::SIGKILL),
                    "hang-stage" => {
                        // Stopped beyond its hang timeout: the launcher must kill and restart it.
                        sig(pid, Signal::SIGSTOP);
                        std::thread::spawn(move || {
                            std::thread::sleep(Duration::from_secs_f64(HANG_STOP_S));
                            let _ = kill(Pid::from_raw(pid), Signal::SIGCONT);
                        });
                    }
                    _ => {
                        // Stopped for 1 s, below its hang timeout: must not be restarted.
                        sig(pid, Signal::SIGSTOP);
                        std::thread::sleep(Duration::from_secs(1));
                        sig(pid, Signal::SIGCONT);
                    }
                }
            }
            "stall-camera" => {
                let Some((pid, name)) = self.stage_pid(launch, rng, Some("geoloc-capture")) else {
                    f.note = "no capture running: not injected".into();
                    f.injected = false;
                    return Ok(f);
                };
                f.target = name;
                f.note = "no frames for 5 s".into();
                sig(pid, Signal::SIGSTOP);
                std::thread::sleep(Duration::from_secs(5));
                sig(pid, Signal::SIGCONT);
            }
            "error-exit" => {
                // The database is gone while a stage restarts: its restarts exit with an error
                // until the database is back.
                let Some((pid, name)) = self.stage_pid(launch, rng, None) else {
                    f.note = "no stage running: not injected".into();
                    f.injected = false;
                    return Ok(f);
                };
                f.target = name;
                let away = work.join("db.away");
                std::fs::rename(&self.db, &away)?;
                sig(pid, Signal::SIGKILL);
                std::thread::sleep(Duration::from_millis(1500));
                std::fs::rename(&away, &self.db)?;
                f.note = "database moved away for 1.5 s".into();
            }
            "disk-full" => {
                let filler = self.out.join("filler");
                let mut written = 0usize;
                if let Ok(mut file) = std::fs::File::create(&filler) {
                    let block = vec![0u8; 64 * 1024];
                    while std::io::Write::write_all(&mut file, &block).is_ok() {
                        written += block.len();
                    }
                }
                f.target = "output tmpfs".into();
                f.note = format!("full for 5 s ({} KiB filler)", written / 1024);
                std::thread::sleep(Duration::from_secs(5));
                let _ = std::fs::remove_file(&filler);
            }
            "db-unreadable" => {
                let away = work.join("db.away");
                std::fs::rename(&self.db, &away)?;
                f.target = "database".into();
                f.note = "moved away for 4 s".into();
                std::thread::sleep(Duration::from_secs(4));
                std::fs::rename(&away, &self.db)?;
            }
            "db-replaced" => {
                // A new copy installed by rename, as an operator would: every stage must notice and
                // restart onto it.
                let new = work.join("db.new");
                let old = work.join("db.old");
                let _ = std::fs::remove_dir_all(&new);
                std::fs::create_dir_all(&new)?;
                for e in std::fs::read_dir(&self.db)? {
                    let e = e?;
                    std::fs::copy(e.path(), new.join(e.file_name()))?;
                }
                std::fs::rename(&self.db, &old)?;
                std::fs::rename(&new, &self.db)?;
                std::fs::remove_dir_all(&old)?;
                f.target = "database".into();
                f.note = "replaced by rename".into();
            }
            "stop-launcher" => {
                let pid = launch.child.id() as i32;
                f.target = "launcher".into();
                f.note = "stopped for 4 s".into();
                sig(pid, Signal::SIGSTOP);
                std::thread::sleep(Duration::from_secs(4));
                sig(pid, Signal::SIGCONT);
            }
            "kill-launcher" => {
                // As systemd would: the supervisor dies, its stages must follow, and it is started
                // again (a fresh run: sequence numbers start over, hence a new epoch).
                Self::stop_subscriber(launch);
                let kids = children(launch.child.id() as i32);
                let _ = launch.child.kill();
                let _ = launch.child.wait();
                let t = Instant::now();
                let mut alive: Vec<String> = Vec::new();
                while t.elapsed() < Duration::from_secs(15) {
                    alive = kids
                        .iter()
                        .filter(|(pid, _)| {
                            std::fs::read_to_string(format!("/proc/{pid}/stat"))
                                .map(|s| {
                                    !s.rsplit(')')
                                        .next()
                                        .unwrap_or("")
                                        .trim_start()
                                        .starts_with('Z')
                                })
                                .unwrap_or(false)
                        })
                        .map(|(p, n)| format!("{n} ({p})"))
                        .collect();
                    if alive.is_empty() {
                        break;
                    }
                    std::thread::sleep(Duration::from_millis(20));
                }
                f.target = "launcher".into();
                f.note = format!(
                    "{} stages followed it in {:.2} s",
                    kids.len() - alive.len(),
                    t.elapsed().as_secs_f64()
                );
                if !alive.is_empty() {
                    self.orphans.extend(alive.iter().cloned());
                    for (pid, _) in &kids {
                        sig(*pid, Signal::SIGKILL);
                    }
                }
                self.launcher_exits
                    .push(format!("killed at {:.1} s", f.t_s));
                *epoch += 1;
                *launch = self.start_launch(*epoch)?;
                f.outage_measured_s = Some(secs(now_ns(), t_ns));
            }
            other => bail!("unknown fault {other}"),
        }
        Ok(f)
    }
}
