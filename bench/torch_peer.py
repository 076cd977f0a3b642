"""PyTorch peer for `gallop bench learner`.

The identical PS-Net (learner/src/psnet.rs: patch convolutions, pre-norm transformer with
ELU feed-forward, masked GRU, latent heads, the visual-skip cross-attention, critic,
decoders, SimSiam predictor), the same loss (MOVE's auxiliary terms + MSE of the action
means and values against fixed targets) and the same batch shapes (the depth and cube CNNs
once per unique frame, gathered by index); one training step = forward, backward, global grad-norm
clip 1.0, Adam. Prints the median step time as JSON. With "network": "mlp", the flat
preset's MLP actor-critic on one minibatch instead.
"""
import json
import sys
import time

import torch
import torch.nn as nn
import torch.nn.functional as F

FRAME, OBS, PRIV, ACT = 45, 450, 48, 12


def mlp(i, hidden, o):
    dims = [i] + list(hidden) + [o]
    layers = []
    for k in range(len(dims) - 1):
        layers.append(nn.Linear(dims[k], dims[k + 1]))
        if k + 2 < len(dims):
            layers.append(nn.ELU())
    return nn.Sequential(*layers)


class Cnn(nn.Module):
    def __init__(s, c):
        super().__init__()
        s.c1 = nn.Conv2d(1, c["conv_channels"], 4, stride=4)
        s.c2 = nn.Conv2d(c["conv_channels"], c["token"], 2, stride=2)

    def forward(s, img):
        x = F.elu(s.c2(F.elu(s.c1(img.unsqueeze(1)))))
        return x.flatten(2).transpose(1, 2)


class Attention(nn.Module):
    def __init__(s, d, h):
        super().__init__()
        s.q, s.k, s.v, s.o = (nn.Linear(d, d) for _ in range(4))
        s.h = h

    def forward(s, q, kv):
        b, lq, d = q.shape
        lk = kv.shape[1]
        dh = d // s.h
        split = lambda x, l: x.reshape(b, l, s.h, dh).transpose(1, 2)
        qq, kk, vv = split(s.q(q), lq), split(s.k(kv), lk), split(s.v(kv), lk)
        att = torch.softmax(qq @ kk.transpose(2, 3) / dh ** 0.5, dim=-1)
        return s.o((att @ vv).transpose(1, 2).reshape(b, lq, d))


class EncoderLayer(nn.Module):
    def __init__(s, c):
        super().__init__()
        d = c["token"]
        s.norm1, s.attn, s.norm2 = nn.LayerNorm(d), Attention(d, c["heads"]), nn.LayerNorm(d)
        s.ff1, s.ff2 = nn.Linear(d, c["ff"]), nn.Linear(c["ff"], d)

    def forward(s, x):
        n = s.norm1(x)
        x = x + s.attn(n, n)
        return x + s.ff2(F.elu(s.ff1(s.norm2(x))))


class MaskedGru(nn.Module):
    def __init__(s, i, h):
        super().__init__()
        s.wx, s.wh, s.h = nn.Linear(i, 3 * h), nn.Linear(h, 3 * h), h

    def forward(s, x, h, keep, t):
        b = x.shape[0] // t
        outs = []
        gx_all = s.wx(x)  # the input projection once for every step, as Gallop's
        for st in range(t):
            h = h * keep[st * b:(st + 1) * b].unsqueeze(1)
            gx, gh = gx_all[st * b:(st + 1) * b], s.wh(h)
            r = torch.sigmoid(gx[:, :s.h] + gh[:, :s.h])
            z = torch.sigmoid(gx[:, s.h:2 * s.h] + gh[:, s.h:2 * s.h])
            n = torch.tanh(gx[:, 2 * s.h:] + r * gh[:, 2 * s.h:])
            h = n + z * (h - n)
            outs.append(h)
        return torch.cat(outs, 0)


class PsNet(nn.Module):
    def __init__(s, c):
        super().__init__()
        d, H, W = c["token"], c["depth"][0], c["depth"][1]
        L = (H // 8) * (W // 8)
        s.c = c
        s.proprio, s.depth = mlp(OBS, [2 * d], d), Cnn(c)
        s.pos = nn.Parameter(torch.zeros(1, 1 + L, d))
        s.layers = nn.ModuleList([EncoderLayer(c) for _ in range(c["layers"])])
        s.gru = MaskedGru(2 * d, c["gru"])
        s.head = nn.Linear(c["gru"], 3 + 2 * c["z"] + c["z_f"] + c["z_c"])
        s.decode_obs = mlp(c["z"], c["decoder_hidden"], FRAME)
        s.decode_front = mlp(c["z_f"], c["decoder_hidden"], c["cube"] ** 2)
        # Surroundings encoder.
        s.s_query, s.s_faces, s.s_foot = mlp(PRIV, [d], d), Cnn(c), mlp(c["foot"], [d], d)
        s.s_cross, s.s_norm1, s.s_norm2 = Attention(d, c["heads"]), nn.LayerNorm(d), nn.LayerNorm(d)
        s.s_ff1, s.s_ff2, s.s_head = nn.Linear(d, c["ff"]), nn.Linear(c["ff"], d), nn.Linear(d, c["z_c"])
        s.predictor = mlp(c["z_c"], c["decoder_hidden"], c["z_c"])
        s.policy = mlp(FRAME + 3 + c["z"] + c["z_f"] + c["z_c"], c["actor_hidden"], ACT)
        # Critic.
        s.c_state, s.c_faces, s.c_foot = mlp(PRIV, [d], d), Cnn(c), mlp(c["foot"], [d], d)
        s.c_fusion, s.c_value = EncoderLayer(c), mlp(2 * d, c["critic_hidden"], 1)
        s.log_std = nn.Parameter(torch.zeros(ACT))

    def visual(s, faces_cnn, foot_mlp, cube, index, foot):
        g, f, sz, _ = cube.shape
        faces = faces_cnn(cube.reshape(g * f, sz, sz)).mean(1).reshape(g, f, -1).index_select(0, index)
        return torch.cat([faces, foot_mlp(foot).unsqueeze(1)], 1)

    def forward(s, frames, index, hist, keep, h0, t, prv, cube, foot):
        c = s.c
        tokens = s.depth(frames).index_select(0, index)
        x = torch.cat([s.proprio(hist).unsqueeze(1), tokens], 1) + s.pos
        for l in s.layers:
            x = l(x)
        g = s.gru(torch.cat([x[:, 0], x[:, 1:].mean(1)], 1), h0, keep, t)
        y = s.head(g)
        z, zf, zc = c["z"], c["z_f"], c["z_c"]
        v, mu, lv, f_, zhc = y[:, :3], y[:, 3:3 + z], y[:, 3 + z:3 + 2 * z], y[:, 3 + 2 * z:3 + 2 * z + zf], y[:, 3 + 2 * z + zf:]
        act = s.policy(torch.cat([hist[:, OBS - FRAME:], v, mu, f_, zhc], 1))
        vis = s.visual(s.s_faces, s.s_foot, cube, index, foot)
        q = s.s_query(prv).unsqueeze(1)
        a = s.s_norm1(vis.mean(1, keepdim=True) + s.s_cross(q, vis))
        a = s.s_norm2(a + s.s_ff2(F.elu(s.s_ff1(a))))
        z_c = s.s_head(a[:, 0])
        cv = torch.cat([s.c_state(prv).unsqueeze(1), s.visual(s.c_faces, s.c_foot, cube, index, foot)], 1)
        cv = s.c_fusion(cv)
        value = s.c_value(torch.cat([cv[:, 0], cv[:, 1:].mean(1)], 1)).squeeze(1)
        return act, value, v, mu, lv, f_, zhc, z_c


def neg_cos(a, b):
    return -F.cosine_similarity(a, b, dim=1, eps=1e-8).mean()


def device(args):
    """`device` ("cpu" or "cuda", the GPU Gallop's vulkan device runs on) and its sync: CUDA
    runs asynchronously, so each clock read waits for the kernels queued before it."""
    dev = torch.device(args.get("device", "cpu"))
    sync = torch.cuda.synchronize if dev.type == "cuda" else (lambda: None)
    return dev, sync


def mlp_main(args):
    """The MLP actor-critic (flat preset): minibatch steps of forward, MSE, backward, clip, Adam."""
    torch.set_num_threads(args["threads"])
    torch.manual_seed(0)
    dev, sync = device(args)
    torch.set_default_device(dev)
    actor = mlp(args["obs"], args["actor"], ACT)
    critic = mlp(args["priv"], args["critic"], 1)
    params = list(actor.parameters()) + list(critic.parameters())
    opt = torch.optim.Adam(params, lr=1e-4)
    b, reps = args["b"], args["repeats"]
    times = []
    for k in range(reps + 1):
        obs, prv = torch.rand(b, args["obs"]) * 2 - 1, torch.rand(b, args["priv"]) * 2 - 1
        act_t, ret = torch.rand(b, ACT), torch.rand(b)
        sync()
        t0 = time.perf_counter()
        loss = ((actor(obs) - act_t) ** 2).mean() + ((critic(prv).reshape(b) - ret) ** 2).mean()
        opt.zero_grad()
        loss.backward()
        torch.nn.utils.clip_grad_norm_(params, 1.0)
        opt.step()
        sync()
        if k > 0:
            times.append(time.perf_counter() - t0)
    times.sort()
    print(json.dumps({"step_s": times[len(times) // 2], "torch": torch.__version__}))


def main():
    args = json.loads(sys.argv[1])
    if args.get("network") == "mlp":
        return mlp_main(args)
    c, t, b, reps = args["cfg"], args["t"], args["b"], args["repeats"]
    torch.set_num_threads(args["threads"])
    torch.manual_seed(0)
    dev, sync = device(args)
    torch.set_default_device(dev)
    net = PsNet(c)
    opt = torch.optim.Adam(net.parameters(), lr=1e-4)
    n = t * b
    H, W, S, K = c["depth"][0], c["depth"][1], c["cube"], c["foot"]
    frames_n = b * ((t + 4) // 5)
    index = torch.tensor([(i // b // 5) * b + i % b for i in range(n)])
    times = []
    for k in range(reps + 1):
        frames = 1 + torch.rand(frames_n, H, W) * 2 - 1
        hist, prv = torch.rand(n, OBS) * 2 - 1, torch.rand(n, PRIV) * 2 - 1
        # Cube maps in the same frame pool as the depth (they refresh together).
        cube, foot = 1 + torch.rand(frames_n, 5, S, S) * 2 - 1, torch.rand(n, K) * 2 - 1
        nxt, vel, act_t, ret = torch.rand(n, FRAME), torch.rand(n, 3), torch.rand(n, ACT), torch.rand(n)
        front = cube[:, 0].reshape(frames_n, S * S).index_select(0, index)
        sync()
        t0 = time.perf_counter()
        act, value, v, mu, lv, f_, zhc, z_c = net(frames, index, hist, torch.ones(n), torch.zeros(b, c["gru"]), t, prv, cube, foot)
        kl = (-0.5 * (1 + lv - mu ** 2 - lv.exp())).mean()
        obs = ((net.decode_obs(mu) - nxt) ** 2).mean()
        loss = ((act - act_t) ** 2).mean() + ((value - ret) ** 2).mean() + kl + obs + ((v - vel) ** 2).mean() \
            + ((net.decode_front(f_) - front) ** 2).mean() \
            + neg_cos(net.predictor(z_c), zhc.detach()) + neg_cos(net.predictor(zhc), z_c.detach())
        sync()
        t1 = time.perf_counter()
        opt.zero_grad()
        loss.backward()
        sync()
        t2 = time.perf_counter()
        torch.nn.utils.clip_grad_norm_(net.parameters(), 1.0)
        opt.step()
        sync()
        if k > 0:
            times.append((t1 - t0, t2 - t1, time.perf_counter() - t2))
    med = lambda xs: sorted(xs)[len(xs) // 2]
    print(json.dumps({"step_s": med([sum(x) for x in times]), "torch": torch.__version__,
                      "phases": [med([x[i] for x in times]) for i in range(3)],
                      "params": sum(p.numel() for p in net.parameters())}))


if __name__ == "__main__":
    main()
