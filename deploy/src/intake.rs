//! The deploy agent's one intake of robot states ([`StateIntake`]): what it drops and why
//! ([`StateRejected`]), so that an old, replayed or broken state never looks fresh.
use crate::protocol::RobotState;

/// The first field of `s` the controller reads that holds a NaN or infinity.
pub(crate) fn non_finite(s: &RobotState) -> Option<&'static str> {
    let fields: [(&'static str, &[f32]); 4] =
        [("rpy", &s.rpy_deg), ("omega", &s.omega), ("q", &s.q), ("dq", &s.dq)];
    fields.into_iter().find(|(_, v)| v.iter().any(|x| !x.is_finite())).map(|(f, _)| f)
}

/// Why [`StateIntake`] drops a 0x0906 state.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum StateRejected {
    /// NaN or infinity in a field the controller reads.
    NonFinite,
    /// The same tick as the newest accepted state (a duplicate or a replay).
    Replayed,
    /// An older tick than the newest accepted state (reordered or replayed late).
    OutOfOrder,
}

impl StateRejected {
    /// The counter name.
    pub fn reason(self) -> &'static str {
        match self {
            StateRejected::NonFinite => "non_finite",
            StateRejected::Replayed => "replayed",
            StateRejected::OutOfOrder => "out_of_order",
        }
    }
}

/// The deploy agent's one intake of robot states: a state reaches the controller (and so
/// refreshes the age its safety rule checks) only if every field it reads is finite and its
/// millisecond tick is newer than the newest accepted one (wrapping u32 arithmetic, so the
/// counter may roll over). A replayed or reordered frame therefore can never make an old
/// state look fresh: with only such frames arriving, the state ages and the controller damps.
#[derive(Debug, Default)]
pub struct StateIntake {
    newest: Option<u32>,
    /// Dropped states by [`StateRejected::reason`].
    pub rejected: std::collections::BTreeMap<&'static str, u64>,
}

impl StateIntake {
    /// Accepts or drops `s` (counted).
    pub fn accept(&mut self, s: &RobotState) -> Result<(), StateRejected> {
        let verdict = if non_finite(s).is_some() {
            Err(StateRejected::NonFinite)
        } else {
            match self.newest.map(|n| s.tick.wrapping_sub(n) as i32) {
                Some(0) => Err(StateRejected::Replayed),
                Some(d) if d < 0 => Err(StateRejected::OutOfOrder),
                _ => Ok(()),
            }
        };
        match verdict {
            Ok(()) => self.newest = Some(s.tick),
            Err(r) => *self.rejected.entry(r.reason()).or_default() += 1,
        }
        verdict
    }
}
