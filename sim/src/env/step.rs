//! One step of the vectorised env, in legged_gym's stages: clip the actions into PD targets,
//! step the physics `decimation` times (each robot's previous target held for its action
//! delay), push robots, then robot by robot its reward, its episode's bookkeeping, its
//! termination, and its reset or its next command, sensors and observation. Each robot is
//! taken to the end of its step before the next, so the random draws keep their order.
use super::output::add;
use super::{StepOut, TERMINATIONS, VecEnv, pick_weights, wrap_angle};
use crate::reward::{self, RewardInputs, TERM_NAMES};
use crate::sim::RobotState;
use gallop_proto::obs::{Proprio, gravity_in_body};
use gallop_proto::obs_spec::{NUM_JOINTS, POLICY_OBS_DIM, PRIVILEGED_OBS_DIM};
use rand::Rng;
use rapier3d::math::Vector;
use std::time::Instant;

/// A robot's base motion in its own frame, as the reward, the terminations and the
/// observation read it.
#[derive(Debug, Clone, Copy)]
struct BodyFrame {
    /// Linear velocity (body frame).
    lin_vel: Vector,
    /// Angular velocity (body frame).
    ang_vel: Vector,
    /// Gravity's direction (body frame).
    gravity: [f32; 3],
}

impl BodyFrame {
    fn of(st: &RobotState) -> Self {
        let inv = st.rot.inverse();
        BodyFrame {
            lin_vel: inv * st.linvel,
            ang_vel: inv * st.angvel,
            gravity: gravity_in_body([st.rot.x, st.rot.y, st.rot.z, st.rot.w]),
        }
    }
}

impl VecEnv {
    /// Applies `actions` (`[N, 12]`, raw policy outputs), steps the physics `decimation`
    /// times, computes rewards and terminations, and resets finished robots.
    pub fn step(&mut self, actions: &[f32]) -> StepOut {
        let n = self.num_envs();
        assert_eq!(actions.len(), n * NUM_JOINTS, "actions must be [N, 12]");
        let targets = self.apply_actions(actions);
        self.step_physics(targets);
        self.push_robots();
        let mut out = StepOut {
            obs: Vec::with_capacity(n * POLICY_OBS_DIM),
            privileged: Vec::with_capacity(n * PRIVILEGED_OBS_DIM),
            rewards: vec![0.0; n],
            dones: vec![0; n],
            timeouts: vec![0; n],
            ..Default::default()
        };
        // Robot by robot, each to the end of its step (its resets and sensors draw from the
        // env's random streams in this order).
        for r in 0..n {
            let st = self.world.state(r);
            let body = BodyFrame::of(&st);
            let (total, base_contact) = self.compute_reward(r, &st, &body);
            out.rewards[r] = total;
            self.advance_episode(r, total, &st);
            match self.check_termination(r, &body, base_contact) {
                Some(cause) => self.end_episode(r, cause, &mut out),
                None => self.continue_episode(r, &st, &body),
            }
            self.write_obs(r, &mut out);
        }
        out
    }

    /// Clips each robot's actions (a non-finite one becomes 0), shifts its action history,
    /// and returns its PD targets (default pose + scale x action).
    fn apply_actions(&mut self, actions: &[f32]) -> Vec<[f32; NUM_JOINTS]> {
        let n = self.num_envs();
        let mut targets = Vec::with_capacity(n);
        for r in 0..n {
            let a: [f32; NUM_JOINTS] = std::array::from_fn(|j| {
                let x = actions[r * NUM_JOINTS + j];
                if x.is_finite() {
                    x.clamp(-self.cfg.action_clip, self.cfg.action_clip)
                } else {
                    0.0
                }
            });
            let s = &mut self.slots[r];
            s.actions = [a, s.actions[0], s.actions[1]];
            let target: [f32; NUM_JOINTS] =
                std::array::from_fn(|j| self.default_q[j] + self.scales[j] * a[j]);
            targets.push(target);
        }
        targets
    }

    /// `decimation` physics steps with the new targets, each robot's previous target held
    /// for its action delay; timed into `times.physics_s`.
    fn step_physics(&mut self, targets: Vec<[f32; NUM_JOINTS]>) {
        let n = self.num_envs();
        let t_physics = Instant::now();
        for k in 0..self.world.cfg.decimation {
            for r in 0..n {
                let d = self.slots[r].dynamics;
                // The action delay: the previous target holds for the first `delay` substeps.
                if k == 0 || k == d.delay {
                    let t = if k < d.delay { self.slots[r].prev_target } else { targets[r] };
                    self.world.set_targets(
                        r,
                        &t,
                        &[d.kp; NUM_JOINTS],
                        &[d.kd; NUM_JOINTS],
                        d.strength,
                    );
                }
            }
            self.world.step_physics();
        }
        self.times.physics_s += t_physics.elapsed().as_secs_f64();
        for (r, t) in targets.into_iter().enumerate() {
            self.slots[r].prev_target = t;
        }
    }

    /// Robot `r`'s reward for this step (the sum of its terms, clipped at 0 with
    /// `only_positive_rewards`) and whether its base touches the terrain. Advances its feet
    /// clock, keeps its terms, and adds them and the tracking errors to the log.
    fn compute_reward(&mut self, r: usize, st: &RobotState, body: &BodyFrame) -> (f32, bool) {
        let feet = self.feet_and_ground(r);
        let clearance = self.feet_clearance(r, feet.as_ref());
        let stumble = self.feet_stumble(r);
        let weights = pick_weights(&self.cfg.rewards, &self.jump_weights, self.slots[r].jump_tile);
        let (v, w, g) = (body.lin_vel, body.ang_vel, body.gravity);
        let s = &self.slots[r];
        let acc: [f32; NUM_JOINTS] =
            std::array::from_fn(|j| (st.dq[j] - s.dq_prev[j]) / self.control_dt);
        let torques = self.world.pd_torques_at(r, &st.q, &st.dq);
        let h = &self.world.robots[r];
        // Non-foot bodies (not colliders: a shank has two) touching the terrain.
        let mut touching: Vec<_> = h
            .limbs
            .iter()
            .chain(&h.torso)
            .filter(|&&c| self.world.touches_ground(c))
            .filter_map(|&c| self.world.physics.colliders[c].parent())
            .collect();
        touching.sort_unstable_by_key(|h| h.into_raw_parts());
        touching.dedup();
        let collisions = touching.len() as u32;
        let base_contact = h.torso.iter().any(|&c| self.world.touches_ground(c));
        let contact: [bool; 4] = std::array::from_fn(|k| self.world.touches_ground(h.feet[k]));
        let s = &mut self.slots[r];
        let air = s.feet.step(contact, self.control_dt, weights.feet_air_time_threshold);
        let gait = if weights.feet_gait != 0.0 {
            s.feet.trot(weights.feet_gait_std, weights.feet_gait_max_err)
        } else {
            0.0
        };
        let height = self.base_height(r, st.pos.z, feet.as_ref());
        let s = &self.slots[r];
        let inputs = RewardInputs {
            command: s.command,
            lin_vel_b: [v.x, v.y, v.z],
            ang_vel_b: [w.x, w.y, w.z],
            gravity_b: g,
            joint_acc: &acc,
            joint_vel: &st.dq,
            torques: &torques,
            actions: [&s.actions[0], &s.actions[1], &s.actions[2]],
            collisions,
            feet_air_time: air,
            feet_gait: gait,
            // With no ground in reach (over a gap) the base is not charged.
            base_height: height.unwrap_or(weights.base_height_target),
            feet_clearance: clearance,
            feet_stumble: stumble,
        };
        let terms = reward::terms(&inputs, weights, self.control_dt);
        let mut total: f32 = terms.iter().sum();
        if self.cfg.only_positive_rewards {
            total = total.max(0.0);
        }
        for (name, t) in TERM_NAMES.iter().zip(terms) {
            add(&mut self.log.reward_terms, name, t as f64);
        }
        let err = ((s.command[0] - v.x).powi(2) + (s.command[1] - v.y).powi(2)).sqrt();
        add(&mut self.log.sums, "lin_vel_error", err as f64);
        add(&mut self.log.sums, "ang_vel_error", (s.command[2] - w.z).abs() as f64);
        self.slots[r].terms = terms;
        let s = &self.slots[r];
        if let Some(h) = height {
            add(&mut self.log.sums, "base_height", h as f64);
        }
        if let Some(t) = &self.terrain {
            let kind = t.cfg.types[s.column].as_str();
            add(&mut self.log.level_sums, kind, s.level as f64);
            add(&mut self.log.level_steps, kind, 1);
            let counts = match self.log.level_counts.get_mut(kind) {
                Some(c) => c,
                None => self.log.level_counts.entry(kind.to_string()).or_default(),
            };
            if counts.len() <= s.level {
                counts.resize(s.level + 1, 0);
            }
            counts[s.level] += 1;
        }
        self.log.steps += 1;
        (total, base_contact)
    }

    /// Counts the step into robot `r`'s episode (steps, command timer, return).
    fn advance_episode(&mut self, r: usize, total: f32, st: &RobotState) {
        let slot = &mut self.slots[r];
        slot.step += 1;
        slot.cmd_timer += 1;
        slot.ret += total as f64;
        slot.dq_prev = st.dq;
        slot.ended = None;
    }

    /// Why robot `r`'s episode ends after this step (`TERMINATIONS`), if it does: a bad
    /// orientation, the base on the terrain, or the time limit, in that order.
    fn check_termination(
        &self,
        r: usize,
        body: &BodyFrame,
        base_contact: bool,
    ) -> Option<&'static str> {
        let g = body.gravity;
        let bad_orientation = g[2] > 0.0
            || g[0].abs() > self.cfg.max_tilt_gravity
            || g[1].abs() > self.cfg.max_tilt_gravity;
        let time_out = self.slots[r].step >= self.max_steps;
        if bad_orientation {
            Some(TERMINATIONS[0])
        } else if base_contact && self.cfg.base_contact_ends {
            Some(TERMINATIONS[1])
        } else if time_out {
            Some(TERMINATIONS[2])
        } else {
            None
        }
    }

    /// Ends robot `r`'s episode for `cause`: its done (and time-out) flags, the log, the
    /// curriculum's verdict, and a reset.
    fn end_episode(&mut self, r: usize, cause: &'static str, out: &mut StepOut) {
        let slot = &mut self.slots[r];
        slot.ended = Some(cause);
        out.dones[r] = 1;
        out.timeouts[r] = (cause == TERMINATIONS[2]) as u8;
        add(&mut self.log.terminations, cause, 1);
        self.log.episodes += 1;
        self.log.return_sum += slot.ret;
        self.log.length_sum += slot.step as f64;
        self.update_curriculum(r, cause != TERMINATIONS[2]);
        self.reset(r);
    }

    /// Robot `r` goes on: a new command when its timer runs out (free walking only), the
    /// heading controller on skill tiles, its sensors, and its next observation frame.
    fn continue_episode(&mut self, r: usize, st: &RobotState, body: &BodyFrame) {
        let slot = &mut self.slots[r];
        if slot.cmd_timer as f32 * self.control_dt >= self.cfg.resample_s {
            slot.cmd_timer = 0;
            // Skill tiles keep their command; free walking draws a new one.
            if slot.heading.is_none() {
                let c = self.sample_command();
                self.slots[r].command = c;
            }
        }
        if let Some(target) = self.slots[r].heading {
            let fwd = st.rot * Vector::X;
            let err = wrap_angle(target - fwd.y.atan2(fwd.x));
            let [lo, hi] = self.cfg.ang_vel_z;
            self.slots[r].command[2] =
                (self.cfg.skills.heading_gain * err).clamp(lo.min(hi), hi.max(lo));
        }
        self.sense(r, false);
        self.scan(r);
        let w = body.ang_vel;
        let p = Proprio { ang_vel_b: [w.x, w.y, w.z], gravity_b: body.gravity, q: st.q, dq: st.dq };
        let slot = &mut self.slots[r];
        let f = slot.obs.frame(&p, slot.command, &slot.actions[0]);
        slot.obs.push(&f);
    }

    /// Pushes: every `push_interval_s` a random base velocity change (domain randomisation).
    fn push_robots(&mut self) {
        let dr = &self.cfg.domain_rand;
        if !dr.enabled || dr.push_interval_s <= 0.0 {
            return;
        }
        let every = (dr.push_interval_s / self.control_dt).round().max(1.0) as u32;
        let v = dr.push_vel;
        for r in 0..self.num_envs() {
            self.slots[r].push_timer += 1;
            if self.slots[r].push_timer >= every {
                self.slots[r].push_timer = 0;
                let dv =
                    Vector::new(self.rng.random_range(-v..=v), self.rng.random_range(-v..=v), 0.0);
                self.world.push(r, dv);
            }
        }
    }
}
