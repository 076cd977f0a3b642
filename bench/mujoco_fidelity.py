"""MuJoCo side of `gallop bench fidelity`, on Gallop's own URDF with Gallop's PD law
tau = kp (q* - q) - kd dq clamped to the torque limits, evaluated every physics step.

Two modes (the JSON argument's "mode"):

"script": scripted trajectories. Each scenario gives the initial base height, joint angles
and base velocity, one joint target per control step and base pushes (a velocity added at a
control step); the robot runs them and every control step records base position, roll,
pitch, yaw, base velocity in the body frame and the PD torques.

"policy" (default): a Gallop snapshot walking. Runs an ONNX policy (Gallop's snapshot contract: `obs [B, 450]`, `state_in [B, 0]` in;
`actions [B, 12]` out) on Gallop's own URDF in MuJoCo with Gallop's task exactly as
`gallop eval` runs it on flat ground: the same observation (10 frames of body angular
velocity x 0.25, gravity in the body frame, command, q - q0, dq x 0.05, last action; oldest
first), the same joint order, action scale and default pose, the same PD law
tau = kp (q* - q) - kd dq clamped to the torque limits and evaluated every physics step,
the same resets, commands (uniform in the ranges, 10% standing, resampled every
`resample_s`) and terminations (|g_xy| > max_tilt_gravity or g_z > 0; the torso touching
the ground). Mean actions, no noise.

Input: one JSON argument (or @file) with the keys below (Gallop's defaults where absent).
Output: one JSON line: tracking terms as fractions of their maximum, episodes, falls by
cause, robot-steps.
"""
import json
import math
import os
import sys

import mujoco
import numpy as np
import onnxruntime as ort

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from mujoco_peer import build  # noqa: E402

JOINTS = [f"{leg}_{j}_joint" for leg in ("FL", "FR", "HL", "HR") for j in ("HipX", "HipY", "Knee")]
SIGMA = 0.25
DEFAULTS = {
    "robots": 16, "seconds": 20.0, "seed": 0,
    "kp": 30.0, "kd": 1.0, "dt": 0.005, "decimation": 4, "physics_dt": None,
    "integrator": "euler",
    # MuJoCo Menagerie's contact settings for its legged robots (elliptic friction cones,
    # impratio 100): with the defaults (pyramidal, 1) MuJoCo's soft friction lets a standing
    # Lite3's feet creep outward until its hind legs fold (-20 deg pitch after 1.4 s at kp 30).
    "cone": "elliptic", "impratio": 100.0,
    # Contact softness of every geom, MuJoCo's solref (time constant s, damping ratio) and
    # solimp; None keeps MuJoCo's defaults ((0.02, 1) and (0.9, 0.95, 0.001, 0.5, 2)).
    "solref": None, "solimp": None,
    "default_leg_pose": [0.0, -0.65, 1.3], "action_scale": [0.125, 0.25, 0.25], "action_clip": 100.0,
    "init_height": 0.34, "reset_joint_noise": 0.05, "reset_tilt": 0.05, "reset_lin_vel": 0.1,
    "lin_vel_x": [-1.0, 1.0], "lin_vel_y": [-0.6, 0.6], "ang_vel_z": [-1.0, 1.0],
    "resample_s": 10.0, "standing_fraction": 0.1, "min_lin_cmd": 0.2,
    "episode_length_s": 20.0, "max_tilt_gravity": 0.7,
    "ang_vel_scale": 0.25, "joint_vel_scale": 0.05, "history": 10, "capsules": False,
    "obs_name": "obs", "state_name": "state_in", "actions_name": "actions",
}


def quat_rotate_inverse(q, v):
    """v (world) in the frame of the body whose orientation is q = (w, x, y, z)."""
    w, x, y, z = q
    r = np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
        [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
        [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
    ])
    return r.T @ v


class Robot:
    """One MjData with Gallop's episode bookkeeping."""

    def __init__(self, model, a, rng, jids, qadr, dadr, torso_geoms, floor):
        self.m, self.a, self.rng = model, a, rng
        self.d = mujoco.MjData(model)
        self.jids, self.qadr, self.dadr, self.torso, self.floor = jids, qadr, dadr, torso_geoms, floor
        self.q0 = np.array(a["default_leg_pose"] * 4)
        self.scale = np.array(a["action_scale"] * 4)

    def command(self):
        a, rng = self.a, self.rng
        if rng.random() < a["standing_fraction"]:
            return np.zeros(3)
        c = np.array([rng.uniform(*a["lin_vel_x"]), rng.uniform(*a["lin_vel_y"]), rng.uniform(*a["ang_vel_z"])])
        if math.hypot(c[0], c[1]) < a["min_lin_cmd"]:
            c[:2] = 0.0
        return c

    def reset(self):
        a, rng, d = self.a, self.rng, self.d
        mujoco.mj_resetData(self.m, d)
        yaw = rng.uniform(-math.pi, math.pi)
        roll, pitch = rng.uniform(-1, 1, 2) * a["reset_tilt"]
        # yaw * pitch * roll, as Gallop's reset
        cy, sy, cp, sp, cr, sr = math.cos(yaw / 2), math.sin(yaw / 2), math.cos(pitch / 2), math.sin(pitch / 2), math.cos(roll / 2), math.sin(roll / 2)
        quat = np.array([cy * cp * cr + sy * sp * sr, cy * cp * sr - sy * sp * cr, cy * sp * cr + sy * cp * sr, sy * cp * cr - cy * sp * sr])
        d.qpos[0:3] = [0.0, 0.0, a["init_height"]]
        d.qpos[3:7] = quat
        d.qvel[0:2] = rng.uniform(-1, 1, 2) * a["reset_lin_vel"]
        q = self.q0 + rng.uniform(-1, 1, 12) * a["reset_joint_noise"]
        lo, hi = self.m.jnt_range[self.jids, 0], self.m.jnt_range[self.jids, 1]
        d.qpos[self.qadr] = np.clip(q, lo, hi)
        mujoco.mj_forward(self.m, d)
        self.cmd = self.command()
        self.cmd_t = 0
        self.t = 0
        self.last = np.zeros(12)
        self.target = q.copy()
        f = self.frame()
        self.hist = np.tile(f, (a["history"], 1))

    def proprio(self):
        d = self.d
        quat = d.qpos[3:7]
        w_b = d.qvel[3:6].copy()  # a free joint's angular velocity is in the body frame
        g_b = quat_rotate_inverse(quat, np.array([0.0, 0.0, -1.0]))
        v_b = quat_rotate_inverse(quat, d.qvel[0:3])
        return w_b, g_b, v_b, d.qpos[self.qadr], d.qvel[self.dadr]

    def frame(self):
        a = self.a
        w_b, g_b, _, q, dq = self.proprio()
        return np.concatenate([w_b * a["ang_vel_scale"], g_b, self.cmd, q - self.q0, dq * a["joint_vel_scale"], self.last])

    def torso_on_ground(self):
        d = self.d
        for i in range(d.ncon):
            c = d.contact[i]
            if (c.geom1 in self.torso and c.geom2 == self.floor) or (c.geom2 in self.torso and c.geom1 == self.floor):
                return True
        return False


def setup(a):
    """The model and the index maps: joints in Gallop's order, their actuators, the torso's
    geoms, the floor; the physics substeps per control step."""
    pdt = a["physics_dt"] or a["dt"]
    substeps = max(1, round(a["dt"] * a["decimation"] / pdt))
    model = build(a["urdf"], a["kp"], a["kd"], pdt, None, a["capsules"], motors=True)
    model.opt.integrator = {"euler": mujoco.mjtIntegrator.mjINT_EULER, "implicitfast": mujoco.mjtIntegrator.mjINT_IMPLICITFAST,
                            "rk4": mujoco.mjtIntegrator.mjINT_RK4}[a["integrator"]]
    model.opt.cone = {"elliptic": mujoco.mjtCone.mjCONE_ELLIPTIC, "pyramidal": mujoco.mjtCone.mjCONE_PYRAMIDAL}[a["cone"]]
    model.opt.impratio = a["impratio"]
    if a["solref"] is not None:
        model.geom_solref[:] = a["solref"]
    if a["solimp"] is not None:
        model.geom_solimp[:, :len(a["solimp"])] = a["solimp"]
    jids = [mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_JOINT, n) for n in JOINTS]
    # actuators were added in the URDF's joint order: map them to JOINTS by their target
    trn = [int(model.actuator_trnid[i, 0]) for i in range(model.nu)]
    acts = [trn.index(j) for j in jids]
    torso = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, "TORSO")
    torso_geoms = {g for g in range(model.ngeom) if model.geom_bodyid[g] == torso}
    floor = next(g for g in range(model.ngeom) if model.geom_type[g] == mujoco.mjtGeom.mjGEOM_PLANE)
    lim = np.array([model.actuator_ctrlrange[i, 1] for i in acts])
    return model, pdt, substeps, jids, model.jnt_qposadr[jids], model.jnt_dofadr[jids], acts, torso_geoms, floor, lim


def pd_step(model, d, a, target, qadr, dadr, acts, lim, substeps):
    """One control step: the PD law evaluated and applied at every physics step."""
    for _ in range(substeps):
        tau = a["kp"] * (target - d.qpos[qadr]) - a["kd"] * d.qvel[dadr]
        d.ctrl[acts] = np.clip(tau, -lim, lim)
        mujoco.mj_step(model, d)


def euler(quat):
    """Roll, pitch, yaw (rad) of a (w, x, y, z) quaternion."""
    w, x, y, z = quat
    roll = math.atan2(2 * (w * x + y * z), 1 - 2 * (x * x + y * y))
    pitch = math.asin(max(-1.0, min(1.0, 2 * (w * y - z * x))))
    yaw = math.atan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))
    return roll, pitch, yaw


def script(a):
    model, pdt, substeps, jids, qadr, dadr, acts, _, _, lim = setup(a)
    out = []
    for sc in a["scenarios"]:
        d = mujoco.MjData(model)
        d.qpos[0:3] = sc["pos"]
        d.qpos[3:7] = [1.0, 0.0, 0.0, 0.0]
        d.qpos[qadr] = sc["q"]
        d.qvel[0:3] = sc["linvel"]
        mujoco.mj_forward(model, d)
        pushes = {int(p[0]): p[1:] for p in sc.get("pushes", [])}
        samples = []
        for k, target in enumerate(sc["targets"]):
            target = np.array(target)
            if k in pushes:
                d.qvel[0:3] += pushes[k]
            pd_step(model, d, a, target, qadr, dadr, acts, lim, substeps)
            quat = d.qpos[3:7]
            tau = np.clip(a["kp"] * (target - d.qpos[qadr]) - a["kd"] * d.qvel[dadr], -lim, lim)
            samples.append([*d.qpos[0:3], *euler(quat), *quat_rotate_inverse(quat, d.qvel[0:3]), *tau])
        out.append({"name": sc["name"], "samples": samples})
    print(json.dumps({"scenarios": out, "physics_dt": pdt, "integrator": a["integrator"], "mujoco": mujoco.__version__}))


def main():
    arg = sys.argv[1]
    a = dict(DEFAULTS)
    a.update(json.loads(open(arg[1:]).read() if arg.startswith("@") else arg))
    if a.get("mode") == "script":
        return script(a)
    model, pdt, substeps, jids, qadr, dadr, acts, torso_geoms, floor, lim = setup(a)

    sess = ort.InferenceSession(a["onnx"], providers=["CPUExecutionProvider"])
    n = a["robots"]
    rng = np.random.default_rng(a["seed"])
    robots = []
    for _ in range(n):
        r = Robot(model, a, rng, jids, qadr, dadr, torso_geoms, floor)
        r.reset()
        robots.append(r)
    control_dt = a["dt"] * a["decimation"]
    max_steps = round(a["episode_length_s"] / control_dt)
    total = math.ceil(a["seconds"] / control_dt)
    lin_sum = ang_sum = 0.0
    steps = 0
    falls = {"bad_orientation": 0, "base_contact": 0}
    episodes = 0
    for _ in range(total):
        obs = np.stack([r.hist.reshape(-1) for r in robots]).astype(np.float32)
        feed = {a["obs_name"]: obs, a["state_name"]: np.zeros((n, 0), np.float32)}
        act = sess.run([a["actions_name"]], feed)[0].astype(np.float64)
        for r, ac in zip(robots, act):
            ac = np.clip(np.nan_to_num(ac), -a["action_clip"], a["action_clip"])
            pd_step(model, r.d, a, r.q0 + r.scale * ac, qadr, dadr, acts, lim, substeps)
            r.last = ac
            w_b, g_b, v_b, _, _ = r.proprio()
            lin_sum += math.exp(-((r.cmd[0] - v_b[0]) ** 2 + (r.cmd[1] - v_b[1]) ** 2) / SIGMA)
            ang_sum += math.exp(-((r.cmd[2] - w_b[2]) ** 2) / SIGMA)
            steps += 1
            r.t += 1
            r.cmd_t += 1
            cause = None
            if g_b[2] > 0.0 or abs(g_b[0]) > a["max_tilt_gravity"] or abs(g_b[1]) > a["max_tilt_gravity"]:
                cause = "bad_orientation"
            elif r.torso_on_ground():
                cause = "base_contact"
            if cause or r.t >= max_steps:
                episodes += 1
                if cause:
                    falls[cause] += 1
                r.reset()
                continue
            if r.cmd_t * control_dt >= a["resample_s"]:
                r.cmd_t = 0
                r.cmd = r.command()
            r.hist = np.roll(r.hist, -1, axis=0)
            r.hist[-1] = r.frame()
    print(json.dumps({
        "tracking_lin_vel": lin_sum / steps, "tracking_ang_vel": ang_sum / steps, "steps": steps,
        "episodes": episodes, "falls": falls, "physics_dt": pdt, "integrator": a["integrator"], "cone": a["cone"], "impratio": a["impratio"],
        "mujoco": mujoco.__version__,
    }))


if __name__ == "__main__":
    main()
