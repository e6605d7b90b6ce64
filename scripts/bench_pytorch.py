"""PyTorch reference for `equibridge bench train`: the same models (PilotNet / quick encoder,
mirrored decoder with its per-pixel output bias, residual maps for every ordered camera pair,
policy MLP), the same losses (per-element means; L_eq in the default shift form, each pair's
error over the two cameras' embedding difference; lambda = 1, 10, 1 as `LossWeights::default`),
the same Adam (torch.optim.Adam) and batch sizes, on synthetic uint8 data. With --rust-bin it
runs `equibridge bench train --json` with the same settings in alternating rounds with its own
and prints both side by side with the median of the rounds' ratios and their range. Run through scripts/bench-pytorch."""
import argparse, json, subprocess, time, statistics
import torch
import torch.nn as nn
import torch.nn.functional as F

VARIANTS = {
    "pilotnet": dict(layers=[(24, 5, 2), (36, 5, 2), (48, 5, 2), (64, 3, 1), (64, 3, 1)], size=(66, 200), dim=128),
    "quick": dict(layers=[(16, 5, 2), (32, 5, 2), (48, 3, 1), (48, 3, 1)], size=(32, 96), dim=64),
}


def feature_sizes(h, w, layers):
    s = [(h, w)]
    for _, k, st in layers:
        h, w = (h - k) // st + 1, (w - k) // st + 1
        s.append((h, w))
    return s


class Encoder(nn.Module):
    def __init__(self, v):
        super().__init__()
        layers, (h, w), d = v["layers"], v["size"], v["dim"]
        cin, convs = 3, []
        for c, k, s in layers:
            convs.append(nn.Conv2d(cin, c, k, s))
            cin = c
        self.convs = nn.ModuleList(convs)
        fh, fw = feature_sizes(h, w, layers)[-1]
        self.embed = nn.Linear(cin * fh * fw, d)

    def forward(self, x):
        x = x * 2 - 1
        for c in self.convs:
            x = F.relu(c(x))
        return self.embed(x.flatten(1))


class Decoder(nn.Module):
    def __init__(self, v):
        super().__init__()
        layers, (h, w), d = v["layers"], v["size"], v["dim"]
        sizes = feature_sizes(h, w, layers)
        c_last = layers[-1][0]
        self.start = (c_last, *sizes[-1])
        self.fc = nn.Linear(d, c_last * sizes[-1][0] * sizes[-1][1])
        mods = []
        for idx in reversed(range(len(layers))):
            cin, k, s = layers[idx]
            cout = 3 if idx == 0 else layers[idx - 1][0]
            (hi, wi), (ht, wt) = sizes[idx + 1], sizes[idx]
            op = (ht - ((hi - 1) * s + k), wt - ((wi - 1) * s + k))
            mods.append(nn.ConvTranspose2d(cin, cout, k, s, output_padding=op))
        self.deconvs = nn.ModuleList(mods)
        self.image_bias = nn.Parameter(torch.zeros(3, h, w))

    def forward(self, z):
        x = F.relu(self.fc(z)).view(z.shape[0], *self.start)
        for i, m in enumerate(self.deconvs):
            x = m(x)
            x = torch.sigmoid(x + self.image_bias) if i == len(self.deconvs) - 1 else F.relu(x)
        return x


class Map(nn.Module):
    def __init__(self, d):
        super().__init__()
        self.l1, self.l2 = nn.Linear(d, 2 * d), nn.Linear(2 * d, d)
        nn.init.zeros_(self.l2.weight)
        nn.init.zeros_(self.l2.bias)

    def forward(self, z):
        return z + self.l2(F.relu(self.l1(z)))


class Repr(nn.Module):
    def __init__(self, v, n):
        super().__init__()
        self.enc, self.dec, self.n = Encoder(v), Decoder(v), n
        self.pairs = [(i, j) for i in range(n) for j in range(n) if i != j]
        self.maps = nn.ModuleList([Map(v["dim"]) for _ in self.pairs])

    def losses(self, x):  # x: [B, n, 3, H, W] in [0, 1]
        b, n = x.shape[:2]
        flat = x.reshape(b * n, *x.shape[2:])
        z = self.enc(flat)
        zc = z.view(b, n, -1)
        rc = (self.dec(z) - flat).square().view(b, n, -1).mean(dim=(0, 2)).sum()
        mapped = [m(zc[:, i]) for m, (i, _) in zip(self.maps, self.pairs)]
        eq = sum(F.mse_loss(zp, zc[:, j]) / (zc[:, j] - zc[:, i]).square().mean().clamp_min(1e-6)
                 for zp, (i, j) in zip(mapped, self.pairs))
        p = len(self.pairs)
        dec = self.dec(torch.cat(mapped)).view(p, b, *x.shape[2:])
        tgt = x[:, [j for _, j in self.pairs]].transpose(0, 1)
        eq_rc = (dec - tgt).square().view(p, -1).mean(1).sum()
        return rc + 10 * eq + eq_rc


def policy_mlp(d, n_actions):
    return nn.Sequential(nn.Linear(d, 100), nn.ReLU(), nn.Linear(100, 50), nn.ReLU(),
                         nn.Linear(50, 10), nn.ReLU(), nn.Linear(10, n_actions))


def sync(dev):
    if dev.type == "cuda":
        torch.cuda.synchronize()


def bench(name, a, dev):
    v = VARIANTS[name]
    h, w = v["size"]
    b, n = a.batch, a.cams
    torch.manual_seed(0)
    model = Repr(v, n).to(dev)
    opt = torch.optim.Adam(model.parameters(), lr=1e-4)
    raw = torch.randint(0, 256, (b, n, h, w, 3), dtype=torch.uint8)

    def step():
        x = raw.to(dev).permute(0, 1, 4, 2, 3).float() / 255
        opt.zero_grad()
        model.losses(x).backward()
        opt.step()

    for _ in range(a.warmup):
        step()
    sync(dev)
    t = time.perf_counter()
    for _ in range(a.repr_steps):
        step()
    sync(dev)
    repr_sps = a.repr_steps * b / (time.perf_counter() - t)

    pol = policy_mlp(v["dim"], a.actions).to(dev)
    popt = torch.optim.Adam(pol.parameters(), lr=1e-4)
    z, act = torch.randn(b, v["dim"], device=dev), torch.randn(b, a.actions, device=dev)

    def pstep():
        popt.zero_grad()
        F.mse_loss(pol(z), act).backward()
        popt.step()

    for _ in range(a.warmup * 5):
        pstep()
    sync(dev)
    t = time.perf_counter()
    for _ in range(a.policy_steps):
        pstep()
    sync(dev)
    pol_sps = a.policy_steps * b / (time.perf_counter() - t)

    enc = model.enc
    img = torch.randint(0, 256, (h, w, 3), dtype=torch.uint8).numpy().tobytes()

    def act(batch):
        buf = torch.frombuffer(bytearray(img * batch), dtype=torch.uint8).view(batch, h, w, 3)
        with torch.no_grad():
            x = buf.to(dev).permute(0, 3, 1, 2).float() / 255
            return pol(enc(x)).cpu().tolist()

    lat = {}
    for batch in (1, 16):
        for _ in range(max(a.warmup, 1)):
            act(batch)
        ts = []
        for _ in range(a.latency_runs):
            t = time.perf_counter()
            act(batch)
            ts.append((time.perf_counter() - t) * 1e3)
        lat[batch] = statistics.median(ts)
    params = sum(p.numel() for p in model.parameters())
    return dict(variant=name, height=h, width=w, n_cams=n, batch=b, parameters=params,
                repr_samples_per_s=repr_sps, policy_samples_per_s=pol_sps,
                latency_b1_ms=lat[1], latency_b16_ms=lat[16])


COLUMNS = [("repr samples/s", "repr_samples_per_s", "{:.1f}", True),
           ("policy samples/s", "policy_samples_per_s", "{:.0f}", True),
           ("act b=1 ms", "latency_b1_ms", "{:.2f}", False),
           ("act b=16 ms", "latency_b16_ms", "{:.2f}", False)]


def rust_rows(a):
    # No matrix product between the timed steps (`--matmul-n 0`): PyTorch's loop has none.
    cmd = [a.rust_bin, "bench", "train", "--json", "--device", a.device, "--threads", str(a.threads),
           "--variants", a.variants, "--cameras", str(a.cams), "--batch", str(a.batch),
           "--repr-steps", str(a.repr_steps), "--matmul-n", "0"]
    out = subprocess.run(cmd, check=True, capture_output=True, text=True).stdout
    report = json.loads(out)
    return {r["variant"]: r for r in report["rows"]}, report


def matmul_gflops(dev, n=1536, reps=3):
    a, b = torch.randn(n, n, device=dev), torch.randn(n, n, device=dev)
    best = float("inf")
    for _ in range(reps):
        sync(dev)
        t = time.perf_counter()
        a @ b
        sync(dev)
        best = min(best, time.perf_counter() - t)
    return 2 * n ** 3 / best / 1e9


def main():
    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("--device", default="cpu")
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--variants", default="pilotnet,quick")
    p.add_argument("--cams", type=int, default=3)
    p.add_argument("--actions", type=int, default=1)
    p.add_argument("--batch", type=int, default=64)
    p.add_argument("--repr-steps", type=int, default=5)
    p.add_argument("--policy-steps", type=int, default=200)
    p.add_argument("--latency-runs", type=int, default=30)
    p.add_argument("--warmup", type=int, default=2)
    # This machine's speed wanders by a third within minutes, so one tch run followed by one
    # PyTorch run measures the machine as much as the frameworks (ratios 0.80-1.13 over four
    # such runs). Rounds alternate which goes first (tch, torch, torch, tch, ...), so a drift
    # that is linear over two rounds cancels, and each ratio comes from two runs seconds apart.
    p.add_argument("--rounds", type=int, default=5,
                   help="alternating tch / PyTorch rounds; the ratio of each round, their median and range")
    p.add_argument("--rust-bin", help="equibridge binary to run side by side (its --json output)")
    a = p.parse_args()
    torch.set_num_threads(a.threads)
    dev = torch.device(a.device)
    names = a.variants.split(",")
    print(f"PyTorch {torch.__version__}, device {dev}, {torch.get_num_threads()} threads; "
          f"fp32 matmul 1536x1536 {matmul_gflops(dev):.1f} GFLOP/s before", flush=True)
    torch_rounds, tch_rounds = [], []
    for r in range(a.rounds):
        tch_first = r % 4 in (0, 3)
        if a.rust_bin and tch_first:
            tch_rounds.append(rust_rows(a)[0])
        torch_rounds.append({n: bench(n, a, dev) for n in names})
        if a.rust_bin and not tch_first:
            tch_rounds.append(rust_rows(a)[0])
        if a.rust_bin:
            got = ", ".join(f"{n} {tch_rounds[-1][n]['repr_samples_per_s'] / torch_rounds[-1][n]['repr_samples_per_s']:.2f}"
                            for n in names)
            print(f"round {r + 1}/{a.rounds} ({'tch' if tch_first else 'torch'} first): "
                  f"repr tch / torch {got}", flush=True)
    print(f"fp32 matmul 1536x1536 {matmul_gflops(dev):.1f} GFLOP/s after; medians over {a.rounds} rounds, "
          "ratios: the median of the rounds' ratios (range)")
    rust = bool(tch_rounds)
    head = "| model | input | cams | batch | params (torch / tch) |"
    for title, _, _, _ in COLUMNS:
        head += f" {title} torch | tch |" + (" tch / torch |" if rust else "")
    print(head)
    print("|" + "---|" * (head.count("|") - 1))
    for n in names:
        r0 = torch_rounds[0][n]
        line = (f"| {n} | 3x{r0['height']}x{r0['width']} | {r0['n_cams']} | {r0['batch']} | "
                f"{r0['parameters']} / {tch_rounds[0][n]['parameters'] if rust else '-'} |")
        for _, key, fmt, better_high in COLUMNS:
            tv = statistics.median(x[n][key] for x in torch_rounds)
            line += " " + fmt.format(tv) + " | "
            if rust:
                line += fmt.format(statistics.median(x[n][key] for x in tch_rounds)) + " |"
                # Ratios read "how many times PyTorch's speed": above 1 means tch is faster.
                ratios = [t[n][key] / p[n][key] if better_high else p[n][key] / t[n][key]
                          for t, p in zip(tch_rounds, torch_rounds)]
                line += f" {statistics.median(ratios):.2f} ({min(ratios):.2f}–{max(ratios):.2f}) |"
            else:
                line += "- |"
        print(line, flush=True)


if __name__ == "__main__":
    main()
