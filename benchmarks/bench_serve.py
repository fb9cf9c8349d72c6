"""Load test of the policy server on loopback: N client processes x M closed-loop requests.

Starts ``python -m torchrl_cdp.serve`` on 127.0.0.1 (a free port) with a policy (by default a
randomly initialised D4RL-size one: observation 17, action 6, ``dql_mlp``, 15 DPM-Solver++ steps,
exported to a temporary file), forks ``--clients`` processes that each send ``--requests``
distinguishable observations one after the other, and checks every reply against the policy
called directly (deterministic mode). Prints the client-side round-trip latency p50 / p99 / max,
the server's own timing, the mean batch, and the lost / wrong counts.

    python benchmarks/bench_serve.py --clients 4 --requests 200
    python benchmarks/bench_serve.py --clients 8 --requests 100 --rate 50   # 50 Hz control loops
"""
from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
TARGET_P99_MS = 20.0


def observation(client: int, request: int, obs_dim: int) -> np.ndarray:
    """The observation client ``client`` sends as request ``request`` (its own, recomputable)."""
    return np.random.default_rng([client, request]).normal(size=obs_dim).astype(np.float32)


def run_client(client: int, port: int, requests: int, warmup: int, rate: float, obs_dim: int, results) -> None:
    from torchrl_cdp.serve import PolicyClient, PolicyClientError, PolicyServerError

    latencies, server_ms, actions, lost = [], [], {}, 0
    period = 1.0 / rate if rate > 0 else 0.0
    try:
        with PolicyClient("127.0.0.1", port, timeout=30) as policy:
            for j in range(warmup):
                policy.infer({"observation": observation(client, requests + j, obs_dim)})
            next_send = time.perf_counter()
            for j in range(requests):
                if period:
                    time.sleep(max(0.0, next_send - time.perf_counter()))
                    next_send += period
                obs = observation(client, j, obs_dim)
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


def start_server(policy_path: Path, args) -> tuple[subprocess.Popen, int]:
    command = [sys.executable, "-m", "torchrl_cdp.serve", "--policy", str(policy_path), "--host", "127.0.0.1",
               "--port", "0", "--deterministic", "--max-batch", str(args.max_batch),
               "--batch-window-ms", str(args.batch_window_ms), "--num-threads", str(args.threads),
               "--log-every", "0", "--log-level", "WARNING"]
    process = subprocess.Popen(command, stdout=subprocess.PIPE, text=True, cwd=REPO)
    line = process.stdout.readline()
    if not line.startswith("torchrl_cdp.serve: listening on"):
        process.kill()
        raise SystemExit(f"the server did not start: {line!r}")
    return process, int(line.rsplit(":", 1)[1])


def percentiles(values) -> dict[str, float]:
    v = np.asarray(values, dtype=np.float64)
    if not v.size:
        return {}
    return {"p50": float(np.percentile(v, 50)), "p90": float(np.percentile(v, 90)),
            "p99": float(np.percentile(v, 99)), "max": float(v.max()), "mean": float(v.mean())}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--clients", type=int, default=4)
    parser.add_argument("--requests", type=int, default=200, help="timed requests per client")
    parser.add_argument("--warmup", type=int, default=10, help="untimed requests per client first")
    parser.add_argument("--rate", type=float, default=0.0, help="requests per second per client (0: closed loop)")
    parser.add_argument("--policy", type=Path, default=None, help="an exported policy (default: a random D4RL-size one)")
    parser.add_argument("--num-steps", type=int, default=15, help="solver steps of the default policy")
    parser.add_argument("--max-batch", type=int, default=32)
    parser.add_argument("--batch-window-ms", type=float, default=2.0)
    parser.add_argument("--threads", type=int, default=1, help="torch threads of the server (and the direct baseline)")
    parser.add_argument("--out", type=Path, default=None, help="write the numbers as JSON")
    args = parser.parse_args()

    import torch

    from torchrl_cdp import ContractiveDiffusionActor
    from torchrl_cdp.export import export_policy, load_policy

    torch.set_num_threads(args.threads)
    with tempfile.TemporaryDirectory() as tmp:
        policy_path = args.policy
        if policy_path is None:
            torch.manual_seed(0)
            actor = ContractiveDiffusionActor(6, 17, num_steps=args.num_steps, action_low=-1.0, action_high=1.0)
            policy_path = export_policy(actor, Path(tmp) / "policy.safetensors", metadata={"bench": "serve"})
        policy = load_policy(policy_path)
        obs_dim = int(np.prod(policy.observation_shape))
        if len(policy.observation_shape) != 1:
            raise SystemExit(f"bench_serve sends flat observations; this policy wants {policy.observation_shape}")

        # the in-process baseline: one observation through the policy, no network
        one = observation(0, 0, obs_dim)
        for _ in range(10):
            policy.act(one, deterministic=True)
        direct = []
        for _ in range(50):
            start = time.perf_counter()
            policy.act(one, deterministic=True)
            direct.append(1000 * (time.perf_counter() - start))

        load_before = os.getloadavg()
        server, port = start_server(policy_path, args)
        try:
            context = mp.get_context("fork")  # children only run the client: numpy, msgpack, websockets
            results = context.Queue()
            clients = [context.Process(target=run_client, args=(i, port, args.requests, args.warmup, args.rate,
                                                                obs_dim, results)) for i in range(args.clients)]
            started = time.perf_counter()
            for process in clients:
                process.start()
            reports = [results.get(timeout=600) for _ in clients]
            wall = time.perf_counter() - started
            for process in clients:
                process.join(30)
            from torchrl_cdp.serve import PolicyClient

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
            if ids:
                want = policy.act(np.stack([observation(report["client"], j, obs_dim) for j in ids]), deterministic=True)
                got = np.stack([report["actions"][j] for j in ids])
                wrong += int((~np.isclose(got, want, atol=1e-4).all(axis=1)).sum())

    total = args.clients * args.requests
    server_ms = np.asarray(server_ms, dtype=np.float64).reshape(-1, 3)
    client_p, direct_p = percentiles(latencies), percentiles(direct)
    server_p, queue_p, infer_p = (percentiles(server_ms[:, k]) for k in range(3))
    print(f"policy: observation {list(policy.observation_shape)} -> action {list(policy.action_shape)}, "
          f"{policy.actor.solver} x {policy.actor.num_steps} steps, server torch threads {args.threads}")
    print(f"load average before / after: {load_before[0]:.2f} / {load_after[0]:.2f} on {os.cpu_count()} cores")
    print(f"direct policy.act, one observation: p50 {direct_p['p50']:.2f} ms, p99 {direct_p['p99']:.2f} ms")
    print(f"{args.clients} clients x {args.requests} requests = {total}: lost {lost}, wrong {wrong}; "
          f"{total / wall:.0f} requests/s over {wall:.1f} s")
    if client_p:
        print(f"round trip (client): p50 {client_p['p50']:.2f} ms, p90 {client_p['p90']:.2f} ms, "
              f"p99 {client_p['p99']:.2f} ms, max {client_p['max']:.2f} ms")
        print(f"server total_ms:     p50 {server_p['p50']:.2f} ms, p99 {server_p['p99']:.2f} ms "
              f"(queue p50 {queue_p['p50']:.2f} ms, policy call p50 {infer_p['p50']:.2f} ms); "
              f"{stats['batches']} batches, mean {stats['mean_batch_rows']:.2f} rows, max {stats['max_batch_rows']}")
        verdict = "PASS" if client_p["p99"] < TARGET_P99_MS and lost == wrong == 0 else "FAIL"
        print(f"target p99 < {TARGET_P99_MS:.0f} ms with no lost or wrong reply: {verdict}")
    if args.out:
        args.out.write_text(json.dumps({
            "args": {k: str(v) if isinstance(v, Path) else v for k, v in vars(args).items()},
            "lost": lost, "wrong": wrong, "requests": total, "wall_s": wall, "client_ms": client_p,
            "server_ms": server_p, "server_queue_ms": queue_p, "server_infer_ms": infer_p, "direct_ms": direct_p,
            "server_stats": stats,
            "load_average": [load_before[0], load_after[0]], "cpu_count": os.cpu_count(),
            "torch": torch.__version__,
        }, indent=2))


if __name__ == "__main__":
    main()
