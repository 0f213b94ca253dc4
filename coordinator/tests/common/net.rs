//! A real network for process tests: network namespaces joined by veth pairs, each link limited
//! to 100 Mbit/s (`tc tbf`) and dropping 1 % of its packets (nftables `numgen`), with 20 ms of
//! delay each way added by a relay in the hub namespace (this kernel has no `netem` qdisc).
//!
//! Topology: a hub namespace (the coordinator, listening on 127.0.0.1 there) and one namespace per
//! other host, each joined to the hub by its own veth pair `10.78.K.1` (hub) — `10.78.K.2` (host).
//! A host reaches the coordinator at `tcp/10.78.K.1:RELAY`: the relay, in the hub, forwards to
//! the coordinator with the delay and can cut a host's traffic (blackhole) and restore it.

use std::io::{Read, Write};
use std::net::{TcpListener, TcpStream};
use std::process::Command;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{mpsc, Arc};
use std::time::{Duration, Instant};

/// Why the network could not be made (the test says it was skipped, and why).
pub type Skip = String;

/// The namespaces, links and relays of one test; removed when dropped.
pub struct Net {
    /// The hub namespace (the coordinator's).
    pub hub: String,
    /// The other hosts' namespaces, in order.
    pub hosts: Vec<String>,
    /// The port the relays listen on, in the hub.
    pub relay_port: u16,
    cut: Vec<Arc<AtomicBool>>,
    stop: Arc<AtomicBool>,
}

fn sh(args: &[&str]) -> Result<(), String> {
    let o = Command::new(args[0])
        .args(&args[1..])
        .output()
        .map_err(|e| format!("{}: {e}", args.join(" ")))?;
    if !o.status.success() {
        return Err(format!(
            "{}: {}",
            args.join(" "),
            String::from_utf8_lossy(&o.stderr).trim()
        ));
    }
    Ok(())
}

/// `nft`, installed from Debian's packages when missing (as root).
fn nft() -> Result<(), Skip> {
    if Command::new("nft").arg("--version").output().is_ok() {
        return Ok(());
    }
    let apt = |args: &[&str]| {
        Command::new("apt-get")
            .args(args)
            .env("DEBIAN_FRONTEND", "noninteractive")
            .output()
            .map(|o| o.status.success())
            .unwrap_or(false)
    };
    let install = ["install", "-y", "--no-install-recommends", "nftables"];
    if apt(&install) || (apt(&["update"]) && apt(&install)) {
        Ok(())
    } else {
        Err("nft is not installed and `apt-get install nftables` failed".into())
    }
}

impl Net {
    /// Builds the hub and `hosts` host namespaces (named after `tag` and this process), or says
    /// why it cannot (not root, no namespaces, no nftables).
    pub fn new(
        tag: &str,
        hosts: usize,
        relay_port: u16,
        coordinator_port: u16,
    ) -> Result<Net, Skip> {
        if unsafe { libc::geteuid() } != 0 {
            return Err("network namespaces need root".into());
        }
        nft()?;
        let base = format!("ddabs-{}-{tag}", std::process::id() % 100_000);
        let hub = format!("{base}-hub");
        let names: Vec<String> = (0..hosts).map(|k| format!("{base}-h{k}")).collect();
        // an earlier, killed run of this test may have left them
        for n in std::iter::once(&hub).chain(&names) {
            let _ = sh(&["ip", "netns", "del", n]);
        }
        let net = Net {
            hub: hub.clone(),
            hosts: names.clone(),
            relay_port,
            cut: (0..hosts)
                .map(|_| Arc::new(AtomicBool::new(false)))
                .collect(),
            stop: Arc::new(AtomicBool::new(false)),
        };
        sh(&["ip", "netns", "add", &hub])
            .map_err(|e| format!("no network namespaces here: {e}"))?;
        sh(&["ip", "-n", &hub, "link", "set", "lo", "up"])?;
        for (k, h) in names.iter().enumerate() {
            let k1 = k + 1;
            sh(&["ip", "netns", "add", h])?;
            sh(&["ip", "-n", h, "link", "set", "lo", "up"])?;
            let (a, b) = (
                format!("dd{k1}a{}", std::process::id() % 10_000),
                format!("dd{k1}b{}", std::process::id() % 10_000),
            );
            sh(&["ip", "link", "add", &a, "type", "veth", "peer", "name", &b])?;
            sh(&["ip", "link", "set", &a, "netns", &hub])?;
            sh(&["ip", "link", "set", &b, "netns", h])?;
            for (ns, dev, ip) in [
                (&hub, &a, format!("10.78.{k1}.1/24")),
                (h, &b, format!("10.78.{k1}.2/24")),
            ] {
                sh(&["ip", "-n", ns, "addr", "add", &ip, "dev", dev])?;
                sh(&["ip", "-n", ns, "link", "set", dev, "up"])?;
                // 100 Mbit/s out of either end
                sh(&[
                    "ip", "netns", "exec", ns, "tc", "qdisc", "add", "dev", dev, "root", "tbf",
                    "rate", "100mbit", "burst", "32kbit", "latency", "50ms",
                ])?;
                // 1 % of the packets out of either end dropped
                let table = format!("ddabs{k1}");
                sh(&[
                    "ip", "netns", "exec", ns, "nft", "add", "table", "inet", &table,
                ])?;
                sh(&[
                    "ip",
                    "netns",
                    "exec",
                    ns,
                    "nft",
                    "add",
                    "chain",
                    "inet",
                    &table,
                    "out",
                    "{ type filter hook output priority 0; policy accept; }",
                ])?;
                sh(&[
                    "ip", "netns", "exec", ns, "nft", "add", "rule", "inet", &table, "out",
                    "oifname", dev, "numgen", "random", "mod", "100", "0", "drop",
                ])?;
            }
        }
        for k in 0..hosts {
            net.relay(k, coordinator_port)?;
        }
        Ok(net)
    }

    /// The endpoint host `k` reaches the coordinator at.
    pub fn endpoint(&self, k: usize) -> String {
        format!("tcp/10.78.{}.1:{}", k + 1, self.relay_port)
    }

    /// Cuts (`true`) or restores host `k`'s traffic: the relay stops forwarding without closing
    /// anything, as a network that drops everything does.
    pub fn cut(&self, k: usize, cut: bool) {
        self.cut[k].store(cut, Ordering::SeqCst);
    }

    /// A command run in namespace `ns`.
    pub fn command(ns: &str, program: &str) -> Command {
        let mut c = Command::new("ip");
        c.args(["netns", "exec", ns, program]);
        c
    }

    /// Starts the relay of host `k` in the hub: `10.78.K.1:RELAY` to `127.0.0.1:coordinator_port`.
    fn relay(&self, k: usize, coordinator_port: u16) -> Result<(), Skip> {
        let hub = self.hub.clone();
        let addr = format!("10.78.{}.1:{}", k + 1, self.relay_port);
        let (cut, stop) = (self.cut[k].clone(), self.stop.clone());
        let (ready_tx, ready_rx) = mpsc::channel();
        std::thread::spawn(move || {
            let listener = enter(&hub)
                .and_then(|_| TcpListener::bind(&addr).map_err(|e| format!("{addr}: {e}")));
            let listener = match listener {
                Ok(l) => {
                    let _ = ready_tx.send(Ok(()));
                    l
                }
                Err(e) => {
                    let _ = ready_tx.send(Err(e));
                    return;
                }
            };
            listener.set_nonblocking(true).unwrap();
            while !stop.load(Ordering::SeqCst) {
                match listener.accept() {
                    Ok((down, _)) => {
                        let _ = down.set_nonblocking(false);
                        // the socket to the coordinator is made here, in the hub
                        let Ok(up) = TcpStream::connect(("127.0.0.1", coordinator_port)) else {
                            continue;
                        };
                        let _ = up.set_nodelay(true);
                        let _ = down.set_nodelay(true);
                        pump(
                            down.try_clone().unwrap(),
                            up.try_clone().unwrap(),
                            cut.clone(),
                            stop.clone(),
                        );
                        pump(up, down, cut.clone(), stop.clone());
                    }
                    Err(_) => std::thread::sleep(Duration::from_millis(20)),
                }
            }
        });
        ready_rx.recv().map_err(|e| e.to_string())?
    }
}

/// Moves the calling thread into network namespace `ns`.
fn enter(ns: &str) -> Result<(), String> {
    let f = std::fs::File::open(format!("/run/netns/{ns}")).map_err(|e| format!("{ns}: {e}"))?;
    use std::os::fd::AsRawFd;
    if unsafe { libc::setns(f.as_raw_fd(), libc::CLONE_NEWNET) } != 0 {
        return Err(format!("setns {ns}: {}", std::io::Error::last_os_error()));
    }
    Ok(())
}

/// The relay's delay, each way.
pub const DELAY: Duration = Duration::from_millis(20);

/// Copies `from` to `to`, each piece [`DELAY`] later than it arrived, in order; while `cut` is set
/// nothing moves (as on a link that carries nothing: the peers' leases run out and they close).
fn pump(mut from: TcpStream, mut to: TcpStream, cut: Arc<AtomicBool>, stop: Arc<AtomicBool>) {
    let (tx, rx) = mpsc::channel::<(Instant, Vec<u8>)>();
    let (cut2, stop2) = (cut.clone(), stop.clone());
    std::thread::spawn(move || {
        let mut buf = vec![0u8; 64 << 10];
        loop {
            while cut2.load(Ordering::SeqCst) && !stop2.load(Ordering::SeqCst) {
                std::thread::sleep(Duration::from_millis(20));
            }
            match from.read(&mut buf) {
                Ok(0) | Err(_) => break,
                Ok(n) => {
                    if tx
                        .send((Instant::now() + DELAY, buf[..n].to_vec()))
                        .is_err()
                    {
                        break;
                    }
                }
            }
            if stop2.load(Ordering::SeqCst) {
                break;
            }
        }
    });
    std::thread::spawn(move || {
        while let Ok((due, bytes)) = rx.recv() {
            let now = Instant::now();
            if due > now {
                std::thread::sleep(due - now);
            }
            while cut.load(Ordering::SeqCst) && !stop.load(Ordering::SeqCst) {
                std::thread::sleep(Duration::from_millis(20));
            }
            if to.write_all(&bytes).is_err() || stop.load(Ordering::SeqCst) {
                break;
            }
        }
        let _ = to.shutdown(std::net::Shutdown::Both);
    });
}

impl Drop for Net {
    fn drop(&mut self) {
        self.stop.store(true, Ordering::SeqCst);
        for n in std::iter::once(&self.hub).chain(&self.hosts) {
            let _ = sh(&["ip", "netns", "del", n]);
        }
    }
}
