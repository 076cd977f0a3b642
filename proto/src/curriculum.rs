//! Where robots are on the curriculum, per terrain type as robot-steps per level (level 0
//! first): between the wire's `pb::LevelCounts` maps (chunks' `EpisodeStats.level_counts`,
//! snapshots' `curriculum`) and the plain, ordered map the env, the learner's checkpoint and
//! the registry's index keep.
use crate::pb::LevelCounts;
use std::collections::{BTreeMap, HashMap};

/// Per terrain type, robot-steps per level.
pub type Counts = BTreeMap<String, Vec<u64>>;

/// `counts` as the wire carries them.
pub fn to_wire(counts: &Counts) -> HashMap<String, LevelCounts> {
    counts.iter().map(|(k, v)| (k.clone(), LevelCounts { steps: v.clone() })).collect()
}

/// The wire's counts as a plain map.
pub fn from_wire(wire: &HashMap<String, LevelCounts>) -> Counts {
    wire.iter().map(|(k, v)| (k.clone(), v.steps.clone())).collect()
}
