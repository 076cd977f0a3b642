//! TensorBoard event files for the run folder (`tb/events.out.tfevents.<time>.<host>`), fed
//! from the same [`crate::runner::IterationLog`] that becomes a line of `metrics.jsonl`.
//!
//! No maintained Rust crate writes them, so this is the format itself: TFRecord framing (a
//! little-endian u64 length, its masked CRC-32C, the bytes, their masked CRC-32C) around
//! `tensorflow.Event` messages, declared here with prost for the few fields used: the
//! file version, scalar summaries (`simple_value`), a text summary (the run's config), and
//! a `SessionLog` START at a resume, which makes TensorBoard drop the events of the old run
//! from that step on (the iterations redone after the checkpoint).
//!
//! Tags follow legged_gym / rsl_rl's groups ([`tag`]): `Train/`, `Loss/`, `Episode/`,
//! `Perf/`, `Curriculum/`, plus `PSNet/`; step = iteration.
use prost::Message;
use std::io::Write;
use std::path::{Path, PathBuf};

/// `tensorflow.Event` (tensorflow/core/util/event.proto), the fields Gallop writes.
#[derive(Clone, PartialEq, Message)]
pub struct Event {
    /// Seconds since the epoch.
    #[prost(double, tag = "1")]
    pub wall_time: f64,
    /// The iteration.
    #[prost(int64, tag = "2")]
    pub step: i64,
    /// "brain.Event:2" in the first event of a file.
    #[prost(string, optional, tag = "3")]
    pub file_version: Option<String>,
    /// Scalars or text.
    #[prost(message, optional, tag = "5")]
    pub summary: Option<Summary>,
    /// START at a resume (6 is the deprecated `log_message`).
    #[prost(message, optional, tag = "7")]
    pub session_log: Option<SessionLog>,
}

/// `tensorflow.Summary`.
#[derive(Clone, PartialEq, Message)]
pub struct Summary {
    /// One value per tag.
    #[prost(message, repeated, tag = "1")]
    pub value: Vec<SummaryValue>,
}

/// `tensorflow.Summary.Value`.
#[derive(Clone, PartialEq, Message)]
pub struct SummaryValue {
    /// The tag, e.g. `Loss/surrogate`.
    #[prost(string, tag = "1")]
    pub tag: String,
    /// A scalar.
    #[prost(float, optional, tag = "2")]
    pub simple_value: Option<f32>,
    /// A tensor (the text summary's string).
    #[prost(message, optional, tag = "8")]
    pub tensor: Option<TensorProto>,
    /// Which plugin reads it (`text`).
    #[prost(message, optional, tag = "9")]
    pub metadata: Option<SummaryMetadata>,
}

/// `tensorflow.SummaryMetadata`.
#[derive(Clone, PartialEq, Message)]
pub struct SummaryMetadata {
    /// The plugin.
    #[prost(message, optional, tag = "1")]
    pub plugin_data: Option<PluginData>,
}

/// `tensorflow.SummaryMetadata.PluginData`.
#[derive(Clone, PartialEq, Message)]
pub struct PluginData {
    /// e.g. `text`.
    #[prost(string, tag = "1")]
    pub plugin_name: String,
}

/// `tensorflow.TensorProto`, as a scalar string.
#[derive(Clone, PartialEq, Message)]
pub struct TensorProto {
    /// `DT_STRING` = 7.
    #[prost(int32, tag = "1")]
    pub dtype: i32,
    /// Empty: a scalar.
    #[prost(message, optional, tag = "2")]
    pub tensor_shape: Option<TensorShape>,
    /// The string.
    #[prost(bytes = "vec", repeated, tag = "8")]
    pub string_val: Vec<Vec<u8>>,
}

/// `tensorflow.TensorShapeProto` (no dims: a scalar).
#[derive(Clone, PartialEq, Message)]
pub struct TensorShape {}

/// `tensorflow.SessionLog`.
#[derive(Clone, PartialEq, Message)]
pub struct SessionLog {
    /// START = 1.
    #[prost(int32, tag = "1")]
    pub status: i32,
}

const DT_STRING: i32 = 7;
const SESSION_START: i32 = 1;

/// The CRC TFRecord stores: CRC-32C, rotated right by 15 and offset.
pub fn masked_crc(bytes: &[u8]) -> u32 {
    let c = crc32c::crc32c(bytes);
    c.rotate_right(15).wrapping_add(0xa282_ead8)
}

/// One TFRecord: length, its masked CRC, the bytes, their masked CRC.
pub fn frame(data: &[u8]) -> Vec<u8> {
    let len = (data.len() as u64).to_le_bytes();
    let mut out = Vec::with_capacity(data.len() + 16);
    out.extend_from_slice(&len);
    out.extend_from_slice(&masked_crc(&len).to_le_bytes());
    out.extend_from_slice(data);
    out.extend_from_slice(&masked_crc(data).to_le_bytes());
    out
}

/// The TensorBoard tag of a flattened `metrics.jsonl` key (`loss.kl`, `reward.collision`,
/// ...), or None for keys that are not learning curves (`iteration` itself).
pub fn tag(key: &str) -> Option<String> {
    let (head, rest) = key.split_once('.').unwrap_or((key, ""));
    Some(match (head, rest) {
        ("iteration", _) => return None,
        ("loss", r) => format!("Loss/{r}"),
        ("reward", r) => format!("Episode/rew_{r}"),
        ("terminations", r) => format!("Episode/termination_{r}"),
        ("mean_episode_return" | "mean_episode_length" | "episodes", _) => {
            format!("Episode/{head}")
        }
        ("mean_reward", _) => "Train/mean_reward".into(),
        ("diag", r) => format!("Train/{r}"),
        ("terrain_level", r) => format!("Curriculum/level_{r}"),
        ("curriculum", r) => format!("Curriculum/{r}"),
        ("psnet", r) => format!("PSNet/{r}"),
        ("broker", r) => format!("Perf/broker_{r}"),
        (k, "") => format!("Perf/{k}"),
        (k, r) => format!("Train/{k}.{r}"),
    })
}

/// Every numeric leaf of `v` as (dotted key, value), in key order.
pub fn flatten(v: &serde_json::Value) -> Vec<(String, f64)> {
    fn walk(prefix: &str, v: &serde_json::Value, out: &mut Vec<(String, f64)>) {
        match v {
            serde_json::Value::Object(m) => {
                for (k, v) in m {
                    let key = if prefix.is_empty() { k.clone() } else { format!("{prefix}.{k}") };
                    walk(&key, v, out);
                }
            }
            serde_json::Value::Number(n) => {
                if let Some(x) = n.as_f64() {
                    out.push((prefix.to_string(), x));
                }
            }
            _ => {}
        }
    }
    let mut out = Vec::new();
    walk("", v, &mut out);
    out
}

/// An open event file.
pub struct EventWriter {
    path: PathBuf,
    file: std::fs::File,
}

impl EventWriter {
    /// Starts a new event file in `dir` (created if missing). A run that resumes at
    /// `resumed_at` (the checkpoint's iteration) marks it, so TensorBoard drops what the old
    /// file logged past it.
    pub fn create(dir: &Path, resumed_at: Option<u64>) -> std::io::Result<Self> {
        std::fs::create_dir_all(dir)?;
        let now =
            std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).unwrap_or_default();
        let host = std::fs::read_to_string("/etc/hostname")
            .map(|h| h.trim().to_string())
            .unwrap_or_else(|_| "gallop".into());
        // Files of one run sort by creation: seconds, then microseconds.
        let path = dir.join(format!(
            "events.out.tfevents.{}.{host}.{}.{:06}",
            now.as_secs(),
            std::process::id(),
            now.subsec_micros()
        ));
        let file = std::fs::OpenOptions::new().create_new(true).append(true).open(&path)?;
        let mut w = Self { path, file };
        w.write(&Event {
            wall_time: now.as_secs_f64(),
            file_version: Some("brain.Event:2".into()),
            ..Default::default()
        })?;
        if let Some(k) = resumed_at {
            w.write(&Event {
                wall_time: now.as_secs_f64(),
                step: k as i64 + 1,
                session_log: Some(SessionLog { status: SESSION_START }),
                ..Default::default()
            })?;
        }
        Ok(w)
    }

    /// The file being written.
    pub fn path(&self) -> &Path {
        &self.path
    }

    fn write(&mut self, e: &Event) -> std::io::Result<()> {
        self.file.write_all(&frame(&e.encode_to_vec()))?;
        self.file.flush()
    }

    fn now() -> f64 {
        std::time::SystemTime::now()
            .duration_since(std::time::UNIX_EPOCH)
            .unwrap_or_default()
            .as_secs_f64()
    }

    /// The run's config as a text summary (shown in TensorBoard's Text tab).
    pub fn text(&mut self, tag: &str, step: u64, markdown: &str) -> std::io::Result<()> {
        let value = SummaryValue {
            tag: tag.into(),
            tensor: Some(TensorProto {
                dtype: DT_STRING,
                tensor_shape: Some(TensorShape {}),
                string_val: vec![markdown.as_bytes().to_vec()],
            }),
            metadata: Some(SummaryMetadata {
                plugin_data: Some(PluginData { plugin_name: "text".into() }),
            }),
            ..Default::default()
        };
        self.write(&Event {
            wall_time: Self::now(),
            step: step as i64,
            summary: Some(Summary { value: vec![value] }),
            ..Default::default()
        })
    }

    /// Every scalar of one `metrics.jsonl` line, under its [`tag`], at step = its iteration.
    pub fn scalars(&mut self, step: u64, line: &serde_json::Value) -> std::io::Result<()> {
        let value = flatten(line)
            .into_iter()
            .filter_map(|(k, v)| {
                Some(SummaryValue {
                    tag: tag(&k)?,
                    simple_value: Some(v as f32),
                    ..Default::default()
                })
            })
            .collect();
        self.write(&Event {
            wall_time: Self::now(),
            step: step as i64,
            summary: Some(Summary { value }),
            ..Default::default()
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn crc_and_framing_match_tfrecord() {
        // CRC-32C check value of "123456789" (RFC 3720), then TensorFlow's mask.
        assert_eq!(crc32c::crc32c(b"123456789"), 0xe306_9283);
        assert_eq!(
            masked_crc(b"123456789"),
            0xe306_9283u32.rotate_right(15).wrapping_add(0xa282_ead8)
        );
        let f = frame(b"abc");
        assert_eq!(f.len(), 8 + 4 + 3 + 4);
        assert_eq!(&f[..8], &3u64.to_le_bytes());
        assert_eq!(&f[12..15], b"abc");
        assert_eq!(u32::from_le_bytes(f[15..19].try_into().unwrap()), masked_crc(b"abc"));
    }

    #[test]
    fn tags_group_like_legged_gym() {
        for (k, t) in [
            ("loss.surrogate", Some("Loss/surrogate")),
            ("reward.tracking_lin_vel", Some("Episode/rew_tracking_lin_vel")),
            ("terminations.time_out", Some("Episode/termination_time_out")),
            ("mean_episode_length", Some("Episode/mean_episode_length")),
            ("steps_per_s", Some("Perf/steps_per_s")),
            ("broker.chunks_stale", Some("Perf/broker_chunks_stale")),
            ("terrain_level.stairs_up", Some("Curriculum/level_stairs_up")),
            ("psnet.aux.kl", Some("PSNet/aux.kl")),
            ("iteration", None),
        ] {
            assert_eq!(tag(k).as_deref(), t, "{k}");
        }
        let line =
            serde_json::json!({"iteration": 3, "loss": {"kl": 0.5}, "x": null, "reward": {"a": 1}});
        assert_eq!(
            flatten(&line),
            vec![("iteration".into(), 3.0), ("loss.kl".into(), 0.5), ("reward.a".into(), 1.0)]
        );
    }

    #[test]
    fn events_decode_back() {
        let dir = tempfile::tempdir().unwrap();
        let mut w = EventWriter::create(dir.path(), Some(4)).unwrap();
        w.scalars(5, &serde_json::json!({"iteration": 5, "loss": {"kl": 0.25}})).unwrap();
        let bytes = std::fs::read(w.path()).unwrap();
        let mut events = Vec::new();
        let mut at = 0;
        while at < bytes.len() {
            let n = u64::from_le_bytes(bytes[at..at + 8].try_into().unwrap()) as usize;
            assert_eq!(
                u32::from_le_bytes(bytes[at + 8..at + 12].try_into().unwrap()),
                masked_crc(&bytes[at..at + 8])
            );
            let data = &bytes[at + 12..at + 12 + n];
            assert_eq!(
                u32::from_le_bytes(bytes[at + 12 + n..at + 16 + n].try_into().unwrap()),
                masked_crc(data)
            );
            events.push(Event::decode(data).unwrap());
            at += 16 + n;
        }
        assert_eq!(events[0].file_version.as_deref(), Some("brain.Event:2"));
        assert_eq!(
            (events[1].step, events[1].session_log.as_ref().unwrap().status),
            (5, SESSION_START)
        );
        let v = &events[2].summary.as_ref().unwrap().value;
        assert_eq!(
            (events[2].step, v.len(), v[0].tag.as_str(), v[0].simple_value),
            (5, 1, "Loss/kl", Some(0.25))
        );
    }
}
