"""Load test of the policy server on loopback: N client processes x M closed-loop requests.

Starts ``python -m torchrl_cdp.serve`` on 127.0.0.1 (a free port) with a policy, forks
``--clients`` processes that each send ``--requests`` distinguishable observations one after the
other, and checks every reply against the policy called directly (deterministic mode). Prints the
client-side round-trip latency p50 / p99 / max, the server's own timing, the mean batch, and the
lost / wrong counts. ``--config`` picks the randomly initialised policy, exported to a temporary file:

- ``lowdim`` (default): D4RL size, observation 17 -> action 6, ``dql_mlp``, 15 DPM-Solver++ steps;
- ``image_dit``: the imitation example's image policy, two 84 x 84 cameras + 9 proprioceptive
  numbers over 2 steps (ResNet-18 encoders at width 0.25) -> a chunk of 16 x 7 actions from a DiT
  (d_model 64, 2 layers), 15 steps; skipped with the reason when ``export_policy`` refuses it;
- ``all``: both, one after the other.

``--compile on`` serves (and times the direct baseline) with the sampler compiled (``python -m torchrl_cdp.serve
--compile``, ``DeployedPolicy.compile_sampler``); ``--compile both`` runs each config eager, then compiled
(``<config>_compiled``), side by side in one run.

    python benchmarks/bench_serve.py --clients 4 --requests 200
    python benchmarks/bench_serve.py --config all --clients 4 --out benchmarks/results_serve.json
    python benchmarks/bench_serve.py --clients 8 --requests 100 --rate 50   # 50 Hz control loops
    python benchmarks/bench_serve.py --config all --compile both --out benchmarks/results_serve_compiled.json
"""
from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import os
import platform
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
TARGET_P99_MS = 20.0


def observation(client: int, request: int, layout: dict):
    """The observation client ``client`` sends as request ``request`` (its own, recomputable): one float32
    array for ``layout = {None: (shape, dtype)}``, else ``{key: array}`` (uint8 images)."""
    rng = np.random.default_rng([client, request])
    values = {key: rng.integers(0, 256, size=shape, dtype=np.uint8) if dtype == "uint8" else
              rng.normal(size=shape).astype(np.float32) for key, (shape, dtype) in layout.items()}
    return values[None] if None in values else values


def stack(observations: list):
    if isinstance(observations[0], dict):
        return {key: np.stack([o[key] for o in observations]) for key in observations[0]}
    return np.stack(observations)


def run_client(client: int, port: int, requests: int, warmup: int, rate: float, layout: dict, results) -> None:
    from torchrl_cdp.serve import PolicyClient, PolicyClientError, PolicyServerError

    latencies, server_ms, actions, lost = [], [], {}, 0
    period = 1.0 / rate if rate > 0 else 0.0
    try:
        with PolicyClient("127.0.0.1", port, timeout=30) as policy:
            for j in range(warmup):
                policy.infer({"observation": observation(client, requests + j, layout)})
            next_send = time.perf_counter()
            for j in range(requests):
                if period:
                    time.sleep(max(0.0, next_send - time.perf_counter()))
                    next_send += period
                obs = observation(client, j, layout)
                start = time.perf_counter()
                try:
                    reply = policy.infer({"observation": obs})
                except (PolicyClientError, PolicyServerError):
                    lost += 1
                    continue
                latencies.append(1000 * (time.perf_counter() - start))
                timing = reply["server_timing"]
                server_ms.append((timing["total_ms"], timing["queue_ms"], timing["infer_ms"]))
                actions[j] = reply["action"]
    except Exception as err:  # noqa: BLE001 - a client that cannot run loses all of its requests
        results.put({"client": client, "error": f"{type(err).__name__}: {err}", "lost": requests})
        return
    results.put({"client": client, "latencies": latencies, "server_ms": server_ms, "actions": actions, "lost": lost})


def start_server(policy_path: Path, args, compiled: bool = False) -> tuple[subprocess.Popen, int]:
    from torchrl_cdp.serve.launch import launch_server

    return launch_server(policy_path, "--deterministic", "--max-batch", str(args.max_batch), "--batch-window-ms",
                         str(args.batch_window_ms), "--num-threads", str(args.threads),
                         *(["--compile"] if compiled else []), cwd=REPO)


def percentiles(values) -> dict[str, float]:
    v = np.asarray(values, dtype=np.float64)
    if not v.size:
        return {}
    return {"p50": float(np.percentile(v, 50)), "p90": float(np.percentile(v, 90)),
            "p99": float(np.percentile(v, 99)), "max": float(v.max()), "mean": float(v.mean())}


def make_policy(config: str, folder: Path, num_steps: int) -> Path:
    """Export the randomly initialised policy of ``config``; PolicyFileError when export refuses it."""
    import torch

    from torchrl_cdp import ContractiveDiffusionActor
    from torchrl_cdp.export import export_policy

    torch.manual_seed(0)
    if config == "lowdim":
        actor = ContractiveDiffusionActor(6, 17, num_steps=num_steps, action_low=-1.0, action_high=1.0)
    else:
        from torchrl_cdp.modules.policy_config import ObservationEncoderConfig, build_encoder

        encoder = build_encoder(ObservationEncoderConfig(9, ["agentview_image", "robot0_eye_in_hand_image"], obs_steps=2,
                                                         image_size=[84, 84], crop_size=[76, 76], width=0.25,
                                                         image_features=64))
        actor = ContractiveDiffusionActor((16, 7), None, observation_encoder=encoder, num_steps=num_steps,
                                          action_low=-1.0, action_high=1.0, denoiser_type="dit",
                                          denoiser_kwargs={"d_model": 64, "num_layers": 2, "num_heads": 4})
        actor.eval()  # centre crops
    return export_policy(actor, folder / f"{config}.safetensors", metadata={"bench": "serve", "config": config})


def run_config(name: str, policy_path: Path, args, compiled: bool = False) -> dict:
    """Serve ``policy_path`` (its sampler compiled with ``compiled``), drive it with the clients, print and return
    the numbers."""
    import torch

    from torchrl_cdp.export import load_policy
    from torchrl_cdp.serve import PolicyClient
    from torchrl_cdp.serve.protocol import observation_layout

    policy = load_policy(policy_path)
    if compiled:
        policy.compile_sampler()
    layout, _ = observation_layout(policy)

    # the in-process baseline: one observation through the policy, no network
    one = stack([observation(0, 0, layout)])
    for _ in range(5):
        policy.act(one, deterministic=True)
    direct = []
    for _ in range(30):
        start = time.perf_counter()
        policy.act(one, deterministic=True)
        direct.append(1000 * (time.perf_counter() - start))

    load_before = os.getloadavg()
    server, port = start_server(policy_path, args, compiled)
    try:
        context = mp.get_context("fork")  # children only run the client: numpy, msgpack, websockets
        results = context.Queue()
        clients = [context.Process(target=run_client, args=(i, port, args.requests, args.warmup, args.rate,
                                                            layout, results)) for i in range(args.clients)]
        started = time.perf_counter()
        for process in clients:
            process.start()
        reports = [results.get(timeout=1200) for _ in clients]
        wall = time.perf_counter() - started
        for process in clients:
            process.join(30)
        with PolicyClient("127.0.0.1", port) as probe:
            stats = probe.stats()
    finally:
        server.terminate()
        server.wait(30)
    load_after = os.getloadavg()

    lost = sum(r["lost"] for r in reports)
    wrong, latencies, server_ms = 0, [], []
    for report in sorted(reports, key=lambda r: r["client"]):
        if "error" in report:
            print(f"client {report['client']} failed: {report['error']}", file=sys.stderr)
            continue
        latencies += report["latencies"]
        server_ms += report["server_ms"]
        ids = sorted(report["actions"])
        for chunk in range(0, len(ids), 32):  # the direct policy in batches of 32
            part = ids[chunk: chunk + 32]
            want = policy.act(stack([observation(report["client"], j, layout) for j in part]), deterministic=True)
            got = np.stack([report["actions"][j] for j in part])
            wrong += int((~np.isclose(got, want, atol=1e-4).reshape(len(part), -1).all(axis=1)).sum())

    total = args.clients * args.requests
    server_ms = np.asarray(server_ms, dtype=np.float64).reshape(-1, 3)
    client_p, direct_p = percentiles(latencies), percentiles(direct)
    server_p, queue_p, infer_p = (percentiles(server_ms[:, k]) for k in range(3))
    obs = list(layout[None][0]) if None in layout else {str(k): list(shape) for k, (shape, _) in layout.items()}
    print(f"[{name}] policy: observation {obs} -> action {list(policy.action_shape)}, "
          f"{policy.actor.solver} x {policy.actor.num_steps} steps, server torch threads {args.threads}")
    print(f"[{name}] load average before / after: {load_before[0]:.2f} / {load_after[0]:.2f} on {os.cpu_count()} cores")
    print(f"[{name}] direct policy.act, one observation: p50 {direct_p['p50']:.2f} ms, p99 {direct_p['p99']:.2f} ms")
    print(f"[{name}] {args.clients} clients x {args.requests} requests = {total}: lost {lost}, wrong {wrong}; "
          f"{total / wall:.0f} requests/s over {wall:.1f} s")
    if client_p:
        print(f"[{name}] round trip (client): p50 {client_p['p50']:.2f} ms, p90 {client_p['p90']:.2f} ms, "
              f"p99 {client_p['p99']:.2f} ms, max {client_p['max']:.2f} ms")
        print(f"[{name}] server total_ms:     p50 {server_p['p50']:.2f} ms, p99 {server_p['p99']:.2f} ms "
              f"(queue p50 {queue_p['p50']:.2f} ms, policy call p50 {infer_p['p50']:.2f} ms); "
              f"{stats['batches']} batches, mean {stats['mean_batch_rows']:.2f} rows, max {stats['max_batch_rows']}")
        if name.startswith("lowdim"):
            verdict = "PASS" if client_p["p99"] < TARGET_P99_MS and lost == wrong == 0 else "FAIL"
            print(f"[{name}] target p99 < {TARGET_P99_MS:.0f} ms with no lost or wrong reply: {verdict}")
    return {"observation": obs, "action": list(policy.action_shape), "compiled": compiled, "lost": lost, "wrong": wrong,
            "requests": total, "wall_s": wall, "client_ms": client_p, "server_ms": server_p,
            "server_queue_ms": queue_p, "server_infer_ms": infer_p, "direct_ms": direct_p, "server_stats": stats,
            "load_average": [load_before[0], load_after[0]], "torch": torch.__version__}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--config", choices=["lowdim", "image_dit", "all"], default="lowdim")
    parser.add_argument("--clients", type=int, default=4)
    parser.add_argument("--requests", type=int, default=200, help="timed requests per client")
    parser.add_argument("--warmup", type=int, default=10, help="untimed requests per client first")
    parser.add_argument("--rate", type=float, default=0.0, help="requests per second per client (0: closed loop)")
    parser.add_argument("--policy", type=Path, default=None, help="an exported policy (replaces --config's)")
    parser.add_argument("--num-steps", type=int, default=15, help="solver steps of the default policies")
    parser.add_argument("--max-batch", type=int, default=32)
    parser.add_argument("--batch-window-ms", type=float, default=2.0)
    parser.add_argument("--threads", type=int, default=1, help="torch threads of the server (and the direct baseline)")
    parser.add_argument("--compile", choices=["off", "on", "both"], default="off",
                        help="the sampler compiled (server --compile, and the direct baseline); both: eager, then compiled")
    parser.add_argument("--machine", default=None, help="a description of the machine, stored with the results")
    parser.add_argument("--out", type=Path, default=None, help="write the numbers as JSON")
    args = parser.parse_args()

    import torch

    from torchrl_cdp.export import PolicyFileError

    torch.set_num_threads(args.threads)
    configs = ["lowdim", "image_dit"] if args.config == "all" else [args.config]
    numbers: dict[str, dict] = {}
    with tempfile.TemporaryDirectory() as tmp:
        for name in (["given"] if args.policy else configs):
            try:
                policy_path = args.policy or make_policy(name, Path(tmp), args.num_steps)
            except PolicyFileError as err:
                reason = f"export_policy refuses this policy: {err}"
                print(f"[{name}] skipped: {reason}")
                numbers[name] = {"skipped": reason}
                continue
            for compiled in {"off": (False,), "on": (True,), "both": (False, True)}[args.compile]:
                key = f"{name}_compiled" if compiled else name
                numbers[key] = run_config(key, policy_path, args, compiled)
    if args.out:
        args.out.write_text(json.dumps({
            "args": {k: str(v) if isinstance(v, Path) else v for k, v in vars(args).items()},
            "machine": {"description": args.machine, "cpu": _cpu_model(), "cpu_count": os.cpu_count(),
                        "python": platform.python_version(), "torch": torch.__version__},
            "configs": numbers,
        }, indent=2))


def _cpu_model() -> str | None:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return None


if __name__ == "__main__":
    main()
