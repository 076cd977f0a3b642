//! The Lite3 MotionSDK UDP protocol (shared/reference/lite3/FACTS.md §4): frames as plain
//! data, `check`/`parse` on the way in (with [`ProtocolError::Incomplete`] kept apart from
//! [`ProtocolError::Invalid`]) and `encode` on the way out. Little-endian throughout.
//!
//! Every datagram is a 12-byte header (u32 code, u32 value or body length, u8 type, u24
//! sequence count) and an optional body. Client -> robot: 0x0111 joint command (240-byte
//! body: 12 x position, velocity, torque, kp, kd as f32), 0x0114 take control, 0x0113 give
//! control back, 0x31010C05 reset. Robot -> client: 0x0906 state (336-byte body, or the
//! 368-byte body of newer firmware, whose 32 trailing bytes are ignored).
use gallop_proto::obs_spec::NUM_JOINTS;

/// Header size in bytes.
pub const HEADER_BYTES: usize = 12;
/// Joint command code.
pub const CODE_JOINT_COMMAND: u32 = 0x0111;
/// Give control back to the robot's own controller.
pub const CODE_GIVE_CONTROL: u32 = 0x0113;
/// Take control (SDK mode).
pub const CODE_TAKE_CONTROL: u32 = 0x0114;
/// All joints back to zero.
pub const CODE_RESET: u32 = 0x3101_0C05;
/// High-rate robot state.
pub const CODE_STATE: u32 = 0x0906;
/// Joint command body size.
pub const JOINT_COMMAND_BYTES: usize = NUM_JOINTS * 20;
/// State body size of the SDK struct.
pub const STATE_BYTES: usize = 336;
/// State body size seen on Deeprcs 2.0.153.
pub const STATE_BYTES_NEW: usize = 368;
/// Default robot address (motion host, command port).
pub const DEFAULT_ROBOT_ADDR: &str = "192.168.1.120:43893";
/// Default local port the robot sends state to.
pub const DEFAULT_STATE_PORT: u16 = 43897;

/// One joint's command: τ = kp (q_des - q) + kd (q̇_des - q̇) + τ_ff on the drive.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct JointCmd {
    /// Target position (rad).
    pub position: f32,
    /// Target velocity (rad/s).
    pub velocity: f32,
    /// Feed-forward torque (N m).
    pub torque: f32,
    /// Stiffness.
    pub kp: f32,
    /// Damping.
    pub kd: f32,
}

/// The robot state of one 0x0906 packet.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct RobotState {
    /// Millisecond tick.
    pub tick: u32,
    /// IMU timestamp (ms).
    pub imu_timestamp: i32,
    /// Roll, pitch, yaw in degrees.
    pub rpy_deg: [f32; 3],
    /// Body angular velocity (used as rad/s by the official controllers).
    pub omega: [f32; 3],
    /// Acceleration (m/s²).
    pub acc: [f32; 3],
    /// Joint positions (rad).
    pub q: [f32; NUM_JOINTS],
    /// Joint velocities (rad/s).
    pub dq: [f32; NUM_JOINTS],
    /// Joint torques (N m).
    pub tau: [f32; NUM_JOINTS],
    /// Motor temperatures (°C).
    pub temperature: [f32; NUM_JOINTS],
    /// Contact forces FL, FR, HL, HR x (x, y, z).
    pub contact_force: [f64; 12],
}

/// A decoded datagram.
#[derive(Debug, Clone, PartialEq)]
pub enum Message {
    /// 0x0111.
    JointCommand(Box<[JointCmd; NUM_JOINTS]>),
    /// 0x0114.
    TakeControl,
    /// 0x0113.
    GiveControl,
    /// 0x31010C05.
    Reset,
    /// 0x0906.
    State(Box<RobotState>),
}

/// Why a datagram was not decoded.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum ProtocolError {
    /// Shorter than its header or its declared body.
    #[error("incomplete: {got} bytes, need {need}")]
    Incomplete {
        /// Bytes present.
        got: usize,
        /// Bytes needed.
        need: usize,
    },
    /// Well-framed but not a valid message.
    #[error("invalid: {0}")]
    Invalid(String),
}

fn u32_at(b: &[u8], o: usize) -> u32 {
    u32::from_le_bytes([b[o], b[o + 1], b[o + 2], b[o + 3]])
}
fn f32_at(b: &[u8], o: usize) -> f32 {
    f32::from_le_bytes([b[o], b[o + 1], b[o + 2], b[o + 3]])
}
fn f64_at(b: &[u8], o: usize) -> f64 {
    let mut a = [0u8; 8];
    a.copy_from_slice(&b[o..o + 8]);
    f64::from_le_bytes(a)
}

fn header(code: u32, value: u32, complex: bool) -> Vec<u8> {
    let mut v = Vec::with_capacity(HEADER_BYTES);
    v.extend_from_slice(&code.to_le_bytes());
    v.extend_from_slice(&value.to_le_bytes());
    v.extend_from_slice(&[complex as u8, 0, 0, 0]);
    v
}

/// Cheap check: the datagram holds a full header and its declared body. Returns
/// (code, body range).
pub fn check(b: &[u8]) -> Result<(u32, std::ops::Range<usize>), ProtocolError> {
    if b.len() < HEADER_BYTES {
        return Err(ProtocolError::Incomplete { got: b.len(), need: HEADER_BYTES });
    }
    let code = u32_at(b, 0);
    let value = u32_at(b, 4) as usize;
    match b[8] {
        0 => Ok((code, HEADER_BYTES..HEADER_BYTES)),
        1 => {
            if value > 1024 {
                return Err(ProtocolError::Invalid(format!("body length {value} exceeds 1024")));
            }
            let need = HEADER_BYTES + value;
            if b.len() < need {
                return Err(ProtocolError::Incomplete { got: b.len(), need });
            }
            Ok((code, HEADER_BYTES..need))
        }
        t => Err(ProtocolError::Invalid(format!("type byte {t} is neither 0 nor 1"))),
    }
}

/// Decodes one datagram.
pub fn parse(b: &[u8]) -> Result<Message, ProtocolError> {
    let (code, body) = check(b)?;
    let body = &b[body];
    let complex = b[8] == 1;
    match (code, complex) {
        (CODE_TAKE_CONTROL, false) => Ok(Message::TakeControl),
        (CODE_GIVE_CONTROL, false) => Ok(Message::GiveControl),
        (CODE_RESET, false) => Ok(Message::Reset),
        (CODE_JOINT_COMMAND, true) => {
            if body.len() != JOINT_COMMAND_BYTES {
                return Err(ProtocolError::Invalid(format!(
                    "joint command body is {} bytes, expected {JOINT_COMMAND_BYTES}",
                    body.len()
                )));
            }
            let cmds = std::array::from_fn(|j| {
                let o = 20 * j;
                JointCmd {
                    position: f32_at(body, o),
                    velocity: f32_at(body, o + 4),
                    torque: f32_at(body, o + 8),
                    kp: f32_at(body, o + 12),
                    kd: f32_at(body, o + 16),
                }
            });
            Ok(Message::JointCommand(Box::new(cmds)))
        }
        (CODE_STATE, true) => {
            if body.len() != STATE_BYTES && body.len() != STATE_BYTES_NEW {
                return Err(ProtocolError::Invalid(format!(
                    "state body is {} bytes, expected {STATE_BYTES} or {STATE_BYTES_NEW}",
                    body.len()
                )));
            }
            let imu = |k: usize| f32_at(body, 8 + 4 * k);
            let joint = |j: usize, k: usize| f32_at(body, 44 + 16 * j + 4 * k);
            Ok(Message::State(Box::new(RobotState {
                tick: u32_at(body, 0),
                imu_timestamp: u32_at(body, 4) as i32,
                rpy_deg: [imu(0), imu(1), imu(2)],
                omega: [imu(3), imu(4), imu(5)],
                acc: [imu(6), imu(7), imu(8)],
                q: std::array::from_fn(|j| joint(j, 0)),
                dq: std::array::from_fn(|j| joint(j, 1)),
                tau: std::array::from_fn(|j| joint(j, 2)),
                temperature: std::array::from_fn(|j| joint(j, 3)),
                contact_force: std::array::from_fn(|k| f64_at(body, 240 + 8 * k)),
            })))
        }
        (c, cx) => Err(ProtocolError::Invalid(format!("unknown code 0x{c:X} (type {})", cx as u8))),
    }
}

/// Encodes one datagram (the 336-byte state body).
pub fn encode(m: &Message) -> Vec<u8> {
    match m {
        Message::TakeControl => header(CODE_TAKE_CONTROL, 0, false),
        Message::GiveControl => header(CODE_GIVE_CONTROL, 0, false),
        Message::Reset => header(CODE_RESET, 0, false),
        Message::JointCommand(cmds) => {
            let mut v = header(CODE_JOINT_COMMAND, JOINT_COMMAND_BYTES as u32, true);
            for c in cmds.iter() {
                for x in [c.position, c.velocity, c.torque, c.kp, c.kd] {
                    v.extend_from_slice(&x.to_le_bytes());
                }
            }
            v
        }
        Message::State(s) => {
            let mut v = header(CODE_STATE, STATE_BYTES as u32, true);
            v.extend_from_slice(&s.tick.to_le_bytes());
            v.extend_from_slice(&s.imu_timestamp.to_le_bytes());
            for x in s.rpy_deg.iter().chain(&s.omega).chain(&s.acc) {
                v.extend_from_slice(&x.to_le_bytes());
            }
            for j in 0..NUM_JOINTS {
                for x in [s.q[j], s.dq[j], s.tau[j], s.temperature[j]] {
                    v.extend_from_slice(&x.to_le_bytes());
                }
            }
            v.extend_from_slice(&[0u8; 4]);
            for f in &s.contact_force {
                v.extend_from_slice(&f.to_le_bytes());
            }
            debug_assert_eq!(v.len(), HEADER_BYTES + STATE_BYTES);
            v
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn sample_state() -> RobotState {
        RobotState {
            tick: 123_456,
            imu_timestamp: -7,
            rpy_deg: [1.0, -2.0, 90.0],
            omega: [0.1, 0.2, 0.3],
            acc: [0.0, 0.0, 9.81],
            q: std::array::from_fn(|j| j as f32 * 0.1),
            dq: std::array::from_fn(|j| -(j as f32)),
            tau: std::array::from_fn(|j| j as f32 * 2.0),
            temperature: [35.0; 12],
            contact_force: std::array::from_fn(|k| k as f64 * 1.5),
        }
    }

    #[test]
    fn round_trips() {
        let cmds: [JointCmd; 12] = std::array::from_fn(|j| JointCmd {
            position: j as f32,
            velocity: 0.5,
            torque: -1.0,
            kp: 30.0,
            kd: 1.0,
        });
        for m in [
            Message::TakeControl,
            Message::GiveControl,
            Message::Reset,
            Message::JointCommand(Box::new(cmds)),
            Message::State(Box::new(sample_state())),
        ] {
            let b = encode(&m);
            assert_eq!(parse(&b).unwrap(), m);
        }
        assert_eq!(encode(&Message::JointCommand(Box::new(cmds))).len(), 252);
    }

    #[test]
    fn layout_matches_the_sdk_offsets() {
        let b = encode(&Message::State(Box::new(sample_state())));
        let body = &b[HEADER_BYTES..];
        assert_eq!(u32_at(body, 0), 123_456);
        assert_eq!(f32_at(body, 8 + 4 * 2), 90.0); // yaw
        assert_eq!(f32_at(body, 44 + 16 * 3), 0.3); // joint 3 position
        assert_eq!(f64_at(body, 240 + 8 * 11), 16.5); // HR z contact force
        // The newer 368-byte body parses too (trailing bytes ignored).
        let mut newer = b.clone();
        newer[4..8].copy_from_slice(&(STATE_BYTES_NEW as u32).to_le_bytes());
        newer.extend_from_slice(&[0xAB; 32]);
        assert_eq!(parse(&newer).unwrap(), Message::State(Box::new(sample_state())));
    }

    #[test]
    fn incomplete_and_invalid_are_told_apart() {
        let b = encode(&Message::State(Box::new(sample_state())));
        assert!(matches!(parse(&b[..5]), Err(ProtocolError::Incomplete { .. })));
        assert!(matches!(parse(&b[..100]), Err(ProtocolError::Incomplete { .. })));
        let mut bad = b.clone();
        bad[8] = 7;
        assert!(matches!(parse(&bad), Err(ProtocolError::Invalid(_))));
        let mut unknown = encode(&Message::TakeControl);
        unknown[0] = 0x99;
        assert!(matches!(parse(&unknown), Err(ProtocolError::Invalid(_))));
    }

    #[test]
    fn fuzzed_packets_never_panic() {
        let valid = [
            encode(&Message::State(Box::new(sample_state()))),
            encode(&Message::JointCommand(Box::new([JointCmd::default(); 12]))),
        ];
        let mut s = 0x9E37_79B9u32;
        let mut next = move || {
            s ^= s << 13;
            s ^= s >> 17;
            s ^= s << 5;
            s
        };
        for i in 0..200_000u32 {
            let mut b = if i % 2 == 0 {
                valid[(i / 2 % 2) as usize].clone()
            } else {
                (0..(next() % 400) as usize).map(|_| next() as u8).collect()
            };
            // Mutate a few bytes and sometimes truncate or extend.
            for _ in 0..(next() % 4) {
                if !b.is_empty() {
                    let k = next() as usize % b.len();
                    b[k] = next() as u8;
                }
            }
            match next() % 3 {
                0 => b.truncate(next() as usize % (b.len() + 1)),
                1 => b.extend((0..next() % 64).map(|_| next() as u8)),
                _ => {}
            }
            let _ = parse(&b);
        }
    }
}
