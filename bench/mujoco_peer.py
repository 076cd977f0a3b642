"""MuJoCo peer for `gallop bench sim`.

Two modes. Physics (default): see below. Rays (`"mode": "rays"`): builds the terrain the
Rust side built (the same boxes as static geoms, the ground plane at the same height), casts
the same ray bundles (one origin, many directions each) with `mj_multiRay`, and prints rays/s
and every hit distance (clipped to the cutoff) so the bench can check both sides agree.

Loads Gallop's own configs/robots/lite3.urdf, adds a free base, a ground plane, PD
position actuators (same kp/kd and torque limits), and optionally the same box-stairs tile
as the Rust side; steps N robots (one MjData each, as separate models share nothing) with
the same dt and decimation from the default pose plus small random targets, and prints
env-steps/s on one core as JSON.
"""
import json
import sys
import time

import mujoco
import numpy as np


EFFORT = {"HipX": 24.0, "HipY": 24.0, "Knee": 36.0}


def effort(joint_name):
    """The Lite3's torque limit of a joint (N m), by its kind."""
    return next(v for k, v in EFFORT.items() if k in joint_name)


def build(urdf, kp, kd, dt, stairs, capsules, motors=False):
    """Gallop's URDF with a free base on a ground plane. Position actuators (kp, kd, clamped
    to the torque limits) or, with `motors`, torque motors for a PD law computed outside."""
    spec = mujoco.MjSpec.from_file(urdf)
    spec.option.timestep = dt
    spec.compiler.discardvisual = True
    if capsules:
        # As the Rust side: a capsule of the cylinder's radius and end-to-end length.
        for g in spec.geoms:
            if g.type == mujoco.mjtGeom.mjGEOM_CYLINDER:
                g.type = mujoco.mjtGeom.mjGEOM_CAPSULE
                g.size = [g.size[0], max(g.size[1] - g.size[0], 0.0), 0.0]
    torso = spec.worldbody.first_body()
    torso.add_freejoint()
    torso.pos = [0, 0, 0.375]
    spec.worldbody.add_geom(type=mujoco.mjtGeom.mjGEOM_PLANE, size=[50, 50, 0.1])
    if stairs:
        for (cx, cy, cz, hx, hy, hz) in stairs:
            spec.worldbody.add_geom(type=mujoco.mjtGeom.mjGEOM_BOX, pos=[cx, cy, cz], size=[hx, hy, hz])
    joints = [j for j in spec.joints if j.type == mujoco.mjtJoint.mjJNT_HINGE]
    for j in joints:
        a = spec.add_actuator()
        a.target = j.name
        a.trntype = mujoco.mjtTrn.mjTRN_JOINT
        lim = effort(j.name)
        if motors:
            a.set_to_motor()
            a.ctrllimited = True
            a.ctrlrange = [-lim, lim]
        else:
            a.set_to_position(kp=kp, kv=kd)
        a.forcelimited = True
        a.forcerange = [-lim, lim]
    return spec.compile()


def rays(args):
    spec = mujoco.MjSpec()
    spec.worldbody.add_geom(type=mujoco.mjtGeom.mjGEOM_PLANE, size=[0, 0, 0.1], pos=[0, 0, args["ground_z"]])
    for (cx, cy, cz, hx, hy, hz) in args["boxes"]:
        spec.worldbody.add_geom(type=mujoco.mjtGeom.mjGEOM_BOX, pos=[cx, cy, cz], size=[hx, hy, hz])
    model = spec.compile()
    data = mujoco.MjData(model)
    mujoco.mj_forward(model, data)
    bundles = [(np.array(b["origin"], dtype=np.float64), np.array(b["dirs"], dtype=np.float64).reshape(-1)) for b in args["bundles"]]
    cutoff = args["cutoff"]
    outs = [(np.zeros(len(v) // 3, dtype=np.int32), np.zeros(len(v) // 3)) for _, v in bundles]
    t0 = time.perf_counter()
    for _ in range(args["repeats"]):
        for (p, v), (gid, dist) in zip(bundles, outs):
            mujoco.mj_multiRay(model, data, p, v, None, True, -1, gid, dist, None, len(v) // 3, cutoff)
    dt = time.perf_counter() - t0
    n = sum(len(v) // 3 for _, v in bundles) * args["repeats"]
    hits = [float(min(x, cutoff)) if x >= 0 else cutoff for _, dist in outs for x in dist]
    print(json.dumps({"rays_per_s": n / dt, "mujoco": mujoco.__version__, "ngeom": int(model.ngeom), "dist": hits}))


def main():
    arg = sys.argv[1]
    args = json.loads(open(arg[1:]).read() if arg.startswith("@") else arg)
    if args.get("mode") == "rays":
        return rays(args)
    model = build(args["urdf"], args["kp"], args["kd"], args["dt"], args.get("stairs"), args.get("capsules", False))
    q0 = np.array([0.0, -0.65, 1.3] * 4)
    rng = np.random.default_rng(0)
    datas = []
    for _ in range(args["robots"]):
        d = mujoco.MjData(model)
        d.qpos[7:] = q0
        mujoco.mj_forward(model, d)
        datas.append(d)
    steps = args["steps"]
    dec = args["decimation"]
    t0 = time.perf_counter()
    for s in range(steps):
        for d in datas:
            d.ctrl[:] = q0 + 0.05 * rng.standard_normal(12)
            for _ in range(dec):
                mujoco.mj_step(model, d)
    dt = time.perf_counter() - t0
    print(json.dumps({"env_steps_per_s": steps * len(datas) / dt, "mujoco": mujoco.__version__,
                      "ncon": int(np.mean([d.ncon for d in datas]))}))


if __name__ == "__main__":
    main()
