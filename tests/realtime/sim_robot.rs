//! The simulated Lite3 over UDP on loopback: it streams 0x0906 state, obeys joint commands
//! once control is taken, drops to damping when the commands stop for 1 s, and counts
//! malformed datagrams without falling over.
use gallop_actor::sim_robot::{self, Mode, SimRobotConfig};
use gallop_deploy::protocol::{self, JointCmd, Message};
use std::net::UdpSocket;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

fn free_port() -> u16 {
    UdpSocket::bind("127.0.0.1:0").unwrap().local_addr().unwrap().port()
}

#[test]
fn sim_robot_obeys_commands_and_its_watchdog_damps() {
    let client = UdpSocket::bind("127.0.0.1:0").unwrap();
    client.set_read_timeout(Some(Duration::from_millis(200))).unwrap();
    let robot_port = free_port();
    let cfg = SimRobotConfig {
        listen: format!("127.0.0.1:{robot_port}"),
        state_to: client.local_addr().unwrap().to_string(),
        ..Default::default()
    };
    let stop = Arc::new(AtomicBool::new(false));
    let status = sim_robot::new_status();
    let (s2, st2) = (stop.clone(), status.clone());
    let robot = std::thread::spawn(move || sim_robot::run(&cfg, s2, st2));
    let to = format!("127.0.0.1:{robot_port}");
    let send = |m: &Message| client.send_to(&protocol::encode(m), &to).unwrap();
    // State flows before control is taken.
    let mut buf = [0u8; 1024];
    let (len, _) = client.recv_from(&mut buf).expect("state packets arrive");
    let Ok(Message::State(first)) = protocol::parse(&buf[..len]) else {
        panic!("not a state packet")
    };
    let q_start = first.q;
    // Garbage is counted, not fatal.
    client.send_to(&[0xde, 0xad, 0xbe], &to).unwrap();
    client.send_to(&[0u8; 40], &to).unwrap();
    // Take control and move to the stand pose with the stand-up gains (Kp 100, Kd 2.5),
    // interpolating from where the joints are over 1.5 s, then hold.
    send(&Message::TakeControl);
    let stand: [f32; 12] = std::array::from_fn(|j| [0.0, -0.65, 1.3][j % 3]);
    let t0 = Instant::now();
    let mut last_q = [0.0f32; 12];
    let mut received = 0;
    while t0.elapsed() < Duration::from_millis(2500) {
        let a = (t0.elapsed().as_secs_f32() / 1.5).min(1.0);
        let cmd: [JointCmd; 12] = std::array::from_fn(|j| JointCmd {
            position: q_start[j] + a * (stand[j] - q_start[j]),
            velocity: 0.0,
            torque: 0.0,
            kp: 100.0,
            kd: 2.5,
        });
        send(&Message::JointCommand(Box::new(cmd)));
        while let Ok((len, _)) = {
            client.set_nonblocking(true).unwrap();
            client.recv_from(&mut buf)
        } {
            if let Ok(Message::State(s)) = protocol::parse(&buf[..len]) {
                last_q = s.q;
                received += 1;
            }
        }
        std::thread::sleep(Duration::from_millis(2));
    }
    let s = status.lock().unwrap().clone();
    assert_eq!(s.mode, Mode::Sdk);
    assert!(s.malformed >= 2, "malformed datagrams counted: {}", s.malformed);
    assert!(s.commands > 300, "commands at ~500 Hz: {}", s.commands);
    assert!(received > 1500, "state at ~1 kHz: {received} in 2.5 s");
    for j in 0..12 {
        assert!((last_q[j] - stand[j]).abs() < 0.15, "joint {j} at {} vs {}", last_q[j], stand[j]);
    }
    assert!(
        s.base_height > 0.28,
        "stands: base {} m, roll/pitch {:?}",
        s.base_height,
        s.roll_pitch
    );
    // Commands stop: after the 1 s watchdog the joints are damped and the robot sinks.
    std::thread::sleep(Duration::from_millis(1600));
    let s = status.lock().unwrap().clone();
    assert_eq!(s.mode, Mode::Watchdog);
    assert!(s.base_height < 0.25, "damped joints fold: base {} m", s.base_height);
    stop.store(true, Ordering::Relaxed);
    robot.join().unwrap().unwrap();
}
