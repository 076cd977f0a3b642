//! Depth input for vision policies: where the agent's front depth frames come from.
//!
//! [`DepthSource`] is plain data, one variant per source:
//! - `Udp`: the simulated robot's stream (`gallop sim-robot --depth-to`): one datagram per
//!   frame, [`encode_frame`]'s layout (magic `GDPT`, u32 frame id, u16 height, u16 width,
//!   then height x width f32 metres, little-endian; 0 = no reading).
//! - `File`: a recording, `[F, H, W]` f32 little-endian, replayed at `rate_hz` in a loop.
//! - A RealSense D435i source needs librealsense (or the V4L2 depth node) at 848x480 z16,
//!   millimetres to metres, the same crop/resize to the manifest's `depth_shape`, holes as 0,
//!   the range clip, 10 Hz, and the mount matching the manifest's `camera` (FOV, position,
//!   pitch); it is not written yet.
use std::net::UdpSocket;
use std::time::Instant;

const MAGIC: &[u8; 4] = b"GDPT";
const HEADER: usize = 12;

/// One frame as a datagram.
pub fn encode_frame(id: u32, h: usize, w: usize, data: &[f32]) -> Vec<u8> {
    let mut v = Vec::with_capacity(HEADER + 4 * data.len());
    v.extend_from_slice(MAGIC);
    v.extend_from_slice(&id.to_le_bytes());
    v.extend_from_slice(&(h as u16).to_le_bytes());
    v.extend_from_slice(&(w as u16).to_le_bytes());
    for x in data {
        v.extend_from_slice(&x.to_le_bytes());
    }
    v
}

/// Decodes a frame datagram; the error says what is wrong. Values must be finite and
/// non-negative.
pub fn decode_frame(b: &[u8]) -> Result<(u32, usize, usize, Vec<f32>), String> {
    if b.len() < HEADER || &b[..4] != MAGIC {
        return Err("not a depth frame (magic)".into());
    }
    let id = u32::from_le_bytes(b[4..8].try_into().unwrap());
    let h = u16::from_le_bytes(b[8..10].try_into().unwrap()) as usize;
    let w = u16::from_le_bytes(b[10..12].try_into().unwrap()) as usize;
    if b.len() != HEADER + 4 * h * w {
        return Err(format!(
            "depth frame {h}x{w}: {} bytes, expected {}",
            b.len(),
            HEADER + 4 * h * w
        ));
    }
    let data: Vec<f32> =
        b[HEADER..].chunks_exact(4).map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]])).collect();
    if let Some(i) = data.iter().position(|x| !x.is_finite() || *x < 0.0) {
        return Err(format!("depth frame value {} at {i}", data[i]));
    }
    Ok((id, h, w, data))
}

/// Where depth frames come from.
pub enum DepthSource {
    /// The simulated robot's UDP stream (non-blocking socket, and a datagram buffer reused
    /// across polls).
    Udp(UdpSocket, Vec<u8>),
    /// A recording `[F, H, W]` replayed at `rate_hz`, looping.
    File {
        /// Frames.
        frames: Vec<Vec<f32>>,
        /// Replay rate.
        rate_hz: f32,
        /// Replay start.
        start: Instant,
    },
}

impl DepthSource {
    /// Listens for frame datagrams on `addr`.
    pub fn udp(addr: &str) -> std::io::Result<Self> {
        let s = UdpSocket::bind(addr)?;
        s.set_nonblocking(true)?;
        Ok(DepthSource::Udp(s, vec![0u8; 65_536]))
    }

    /// Loads a recording of `[h, w]` frames.
    pub fn file(path: &std::path::Path, h: usize, w: usize, rate_hz: f32) -> Result<Self, String> {
        let b = std::fs::read(path).map_err(|e| format!("{}: {e}", path.display()))?;
        let n = h * w * 4;
        if b.is_empty() || b.len() % n != 0 {
            return Err(format!(
                "{}: {} bytes is not a whole number of {h}x{w} f32 frames",
                path.display(),
                b.len()
            ));
        }
        let frames = b
            .chunks_exact(n)
            .map(|f| {
                f.chunks_exact(4).map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]])).collect()
            })
            .collect();
        Ok(DepthSource::File { frames, rate_hz, start: Instant::now() })
    }

    /// The newest frame since the last call, if any (`[h, w]` expected; others are dropped
    /// and counted in `bad`).
    pub fn poll(&mut self, h: usize, w: usize, bad: &mut u64) -> Option<Vec<f32>> {
        match self {
            DepthSource::Udp(s, buf) => {
                let mut newest = None;
                while let Ok(len) = s.recv(buf) {
                    match decode_frame(&buf[..len]) {
                        Ok((_, fh, fw, d)) if fh == h && fw == w => newest = Some(d),
                        _ => *bad += 1,
                    }
                }
                newest
            }
            DepthSource::File { frames, rate_hz, start } => {
                let k = (start.elapsed().as_secs_f32() * *rate_hz) as usize % frames.len();
                (frames[k].len() == h * w).then(|| frames[k].clone())
            }
        }
    }
}
