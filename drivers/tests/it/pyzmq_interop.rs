//! Wire compatibility with the reference's own stack (docs/devices.md):
//! pyzmq (libzmq) on the other end, both directions. Python plays the
//! robot against our desktop client, then the desktop against our robot
//! simulator, exchanging the same JSON (Python's `json.dumps`, `NaN` tokens
//! included). Needs python3 with pyzmq (`.ci/deps` installs it); without it
//! the tests say so and pass, unless `VIPER_REQUIRE_PYZMQ` is set, as CI does.

use std::io::{BufRead, BufReader, Write};
use std::process::{Child, ChildStdout, Command as Proc, Stdio};
use std::time::{Duration, Instant};

use drivers::sim::stretch::SimStretchServer;
use drivers::stretch::Command;
use drivers::stretch_link::PubSubClient;

fn have_pyzmq() -> bool {
    let ok = Proc::new("python3")
        .args(["-c", "import zmq"])
        .status()
        .is_ok_and(|s| s.success());
    if !ok {
        assert!(
            std::env::var_os("VIPER_REQUIRE_PYZMQ").is_none(),
            "python3 with pyzmq is required (VIPER_REQUIRE_PYZMQ is set): run .ci/deps"
        );
        eprintln!("python3 with pyzmq not found: interop not tested (.ci/deps installs it)");
    }
    ok
}

fn python(script: &str, args: &[&str]) -> (Child, BufReader<ChildStdout>) {
    let mut child = Proc::new("python3")
        .arg("-c")
        .arg(script)
        .args(args)
        .stdin(Stdio::piped())
        .stdout(Stdio::piped())
        .spawn()
        .unwrap();
    let out = BufReader::new(child.stdout.take().unwrap());
    (child, out)
}

fn line(out: &mut BufReader<ChildStdout>) -> String {
    let mut l = String::new();
    out.read_line(&mut l).unwrap();
    l.trim().to_string()
}

/// A robot in Python as the reference's robot side: SUB to the desktop's
/// commands, PUB of `json.dumps(status, indent=4)` at 50 Hz; applies `z`
/// and reports each command's id.
const PY_ROBOT: &str = r#"
import json, sys, time, zmq
ctx = zmq.Context()
sub = ctx.socket(zmq.SUB); sub.connect(sys.argv[1]); sub.setsockopt_string(zmq.SUBSCRIBE, "")
pub = ctx.socket(zmq.PUB); port = pub.bind_to_random_port("tcp://127.0.0.1")
print("STATUS tcp://127.0.0.1:%d" % port, flush=True)
z, got, mid, t0 = 0.75, 0, 0, time.time()
while got < 2 and time.time() - t0 < 15:
    while sub.poll(0):
        c = json.loads(sub.recv_string())
        z = c.get("z", z); got += 1
        print("CMD %d %s" % (c["message_id"], json.dumps(c.get("z"))), flush=True)
    s = {"base": {"x": 0.0, "theta": 0.0}, "lift": {"pos": z, "force": 0.0}, "arm": {"pos": 0.1, "force": 0.0},
         "end_of_arm": {"wrist_yaw": {"pos": 0.0, "effort": 0.0},
                        "stretch_gripper": {"pos_pct": 0.0, "effort": 0.0}},
         "pimu": {"voltage": float("nan")}, "message_id": mid}
    pub.send_string(json.dumps(s, indent=4)); mid += 1
    time.sleep(0.02)
time.sleep(0.2)
"#;

#[test]
fn our_desktop_client_drives_a_pyzmq_robot() {
    if !have_pyzmq() {
        return;
    }
    let mut c = PubSubClient::bind("tcp://127.0.0.1:0", Duration::from_millis(200)).unwrap();
    let (mut child, mut out) = python(PY_ROBOT, &[c.cmd_endpoint()]);
    let status = line(&mut out);
    let ep = status
        .strip_prefix("STATUS ")
        .unwrap_or_else(|| panic!("python said {status:?}"));
    c.connect_status(ep).unwrap();
    c.wait_status(Duration::from_secs(10)).unwrap();
    c.send(&Command {
        z: Some(0.8),
        ..Default::default()
    })
    .unwrap();
    c.send(&Command {
        x: Some(0.02),
        ..Default::default()
    })
    .unwrap();
    assert_eq!(line(&mut out), "CMD 0 0.8");
    assert_eq!(line(&mut out), "CMD 1 null");
    let t0 = Instant::now();
    while (c.status().map(|s| s.z).unwrap_or(0.0) - 0.8).abs() > 1e-9 {
        assert!(
            t0.elapsed() < Duration::from_secs(5),
            "no status with z = 0.8"
        );
        std::thread::sleep(Duration::from_millis(10));
    }
    let k = c.counters();
    assert!(k.received >= 2 && k.malformed == 0, "{k:?}");
    assert!(child.wait().unwrap().success());
}

/// A desktop in Python as the reference's `robot_utils`: PUB of commands,
/// SUB to the robot's status; sends `{z: 0.8}` and watches the lift get there.
const PY_DESKTOP: &str = r#"
import json, sys, time, zmq
ctx = zmq.Context()
pub = ctx.socket(zmq.PUB); port = pub.bind_to_random_port("tcp://127.0.0.1")
print("CMD tcp://127.0.0.1:%d" % port, flush=True)
status_ep = sys.stdin.readline().strip()
sub = ctx.socket(zmq.SUB); sub.connect(status_ep); sub.setsockopt_string(zmq.SUBSCRIBE, "")
t0, sent = time.time(), False
while time.time() - t0 < 15:
    if not sub.poll(100):
        continue
    s = json.loads(sub.recv_string())
    if not sent and time.time() - t0 > 0.5:   # the slow-joiner pause the reference relies on
        pub.send_string(json.dumps({"z": 0.8, "message_id": 0})); sent = True
    if sent and abs(s["lift"]["pos"] - 0.8) < 1e-3:
        print("REACHED %d" % s["message_id"], flush=True); break
else:
    print("TIMEOUT", flush=True)
"#;

#[test]
fn a_pyzmq_desktop_drives_our_robot_simulator() {
    if !have_pyzmq() {
        return;
    }
    let (mut child, mut out) = python(PY_DESKTOP, &[]);
    let cmd = line(&mut out);
    let ep = cmd
        .strip_prefix("CMD ")
        .unwrap_or_else(|| panic!("python said {cmd:?}"));
    let sim = SimStretchServer::start(ep, "tcp://127.0.0.1:0", Duration::from_millis(20)).unwrap();
    writeln!(child.stdin.as_mut().unwrap(), "{}", sim.status_endpoint).unwrap();
    let reply = line(&mut out);
    assert!(reply.starts_with("REACHED"), "python said {reply:?}");
    assert_eq!(sim.seen.lock().unwrap().clone(), vec![0]);
    assert!(child.wait().unwrap().success());
}
