"""A robot control loop driven through the policy server: robosuite Lift, a chunked imitation policy.

Reads top to bottom: (1) a chunked policy, trained here in a minute on scripted Lift demos
(``torchrl_cdp.experts``, the data ``python -m torchrl_cdp.experts.generate robomimic --task lift``
writes) unless ``--policy`` gives an exported one; (2) ``python -m torchrl_cdp.serve`` started on
127.0.0.1 in a subprocess; (3) the episode loop, the robot's side: observation history ->
:class:`~torchrl_cdp.serve.ActionQueue` (one server query per ``--action-steps`` steps, optional
temporal ensembling) -> ``env.step``. Prints the latency of each chunk query (p50 / p99, client
round trip and the server's share) and the episode's outcome.

    python examples/robot_loop/robot_loop.py                                   # train, serve, 1 episode
    python examples/robot_loop/robot_loop.py --policy lift_chunked.safetensors --episodes 5
    python examples/robot_loop/robot_loop.py --action-steps 1 --temporal-ensemble 0.01     # ACT-style
"""
from __future__ import annotations

import argparse
import json
import os
import signal
import subprocess
import time
from pathlib import Path

import numpy as np
import torch

from torchrl_cdp import ContractiveDiffusionActor, DBCLoss
from torchrl_cdp.data import ObservationNormStats, load_robomimic, make_robomimic_replay_buffer
from torchrl_cdp.experts import ensure_robomimic_dataset
from torchrl_cdp.envs.robosuite import ROBOMIMIC_TASKS, make_robomimic_env
from torchrl_cdp.export import export_policy, load_policy
from torchrl_cdp.serve import ActionQueue, ObservationHistory, PolicyClient
from torchrl_cdp.serve.launch import launch_server

REPO = Path(__file__).resolve().parents[2]


def parse_args(argv=None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--policy", type=Path, default=None,
                        help="an exported chunked policy (observation [obs_steps, 19] -> action [horizon, 7]); "
                             "default: train one here and export it to --out")
    parser.add_argument("--out", type=Path, default=Path("lift_chunked.safetensors"),
                        help="where the trained policy goes")
    parser.add_argument("--demos", type=int, default=20, help="scripted Lift demos to train on (generated once)")
    parser.add_argument("--root", type=Path, default=None, help="folder of generated datasets (default: the cache)")
    parser.add_argument("--train-steps", type=int, default=1500)
    parser.add_argument("--batch-size", type=int, default=256)
    parser.add_argument("--hidden-dim", type=int, default=256, help="width of the residual-MLP denoiser")
    parser.add_argument("--horizon", type=int, default=8, help="actions per chunk")
    parser.add_argument("--obs-steps", type=int, default=2, help="observation history")
    parser.add_argument("--num-steps", type=int, default=15, help="solver steps per chunk")
    parser.add_argument("--action-steps", type=int, default=4, help="actions executed per chunk (receding horizon)")
    parser.add_argument("--temporal-ensemble", type=float, default=None,
                        help="ACT's temporal-ensembling coefficient m (weights exp(-m i), oldest chunk first)")
    parser.add_argument("--episodes", type=int, default=1)
    parser.add_argument("--max-steps", type=int, default=200, help="steps per episode (the paper: 400)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--json", type=Path, default=None, help="also write the numbers as JSON")
    parser.add_argument("--compile", action="store_true",
                        help="serve with the sampler compiled (python -m torchrl_cdp.serve --compile)")
    return parser.parse_args(argv)


# --- (1) the chunked policy: DBC on (observation history, action chunk) windows of scripted demos ---------

def train_policy(args) -> Path:
    task = ROBOMIMIC_TASKS["lift"]
    path = ensure_robomimic_dataset("lift", args.demos, root=args.root, seed=args.seed)
    dataset = load_robomimic(path, obs_keys=task.lowdim_keys)
    buffer = make_robomimic_replay_buffer(dataset, batch_size=args.batch_size, obs_steps=args.obs_steps,
                                          horizon=args.horizon, sampler_seed=args.seed,
                                          observation_normalizer=dataset.obs_stats)
    torch.manual_seed(args.seed)
    actor = ContractiveDiffusionActor((args.horizon, dataset.action_dim), (args.obs_steps, dataset.obs_dim),
                                      action_low=-1.0, action_high=1.0, num_steps=args.num_steps,
                                      denoiser_type="residual_mlp", denoiser_kwargs={"hidden_dim": args.hidden_dim})
    loss_module = DBCLoss(actor)
    optimizer = torch.optim.Adam(loss_module.parameters(), lr=1e-3)
    start = time.perf_counter()
    for step in range(args.train_steps):
        batch = buffer.sample()
        loss = loss_module(batch.select("observation", "action"))
        total = loss["loss_diffusion"] + loss["loss_contraction"]
        optimizer.zero_grad()
        total.backward()
        optimizer.step()
        if step % 500 == 0 or step == args.train_steps - 1:
            print(f"train step {step}: loss {total.item():.4f}")
    print(f"trained {args.train_steps} steps in {time.perf_counter() - start:.0f} s on {len(dataset.demos)} demos")
    # the actor saw normalised observations (per dimension, the same at every history step) and actions in
    # [-1, 1]: the exported policy carries both maps, so the server takes and gives env units
    stats = dataset.obs_stats
    obs_stats = ObservationNormStats(mean=stats.mean.expand(args.obs_steps, -1),
                                     std=stats.std.expand(args.obs_steps, -1), eps=stats.eps)
    normalizer = dataset.action_normalizer
    constant = (normalizer.high - normalizer.low) < normalizer.min_range  # only shifted: keep low there
    low = torch.where(constant, normalizer.low - 1e-3, normalizer.low)
    high = torch.where(constant, normalizer.low + 1e-3, normalizer.high)
    return export_policy(actor, args.out, obs_stats=obs_stats, action_scale=(low, high),
                         metadata={"task": "lift", "horizon": args.horizon, "obs_steps": args.obs_steps,
                                   "demos": args.demos, "train_steps": args.train_steps})


# --- (2) the server, as a robot would reach it: another process, loopback ---------------------------------

def start_server(policy_path: Path, compiled: bool = False) -> tuple[subprocess.Popen, int]:
    env = {**os.environ, "PYTHONPATH": os.pathsep.join(filter(None, [str(REPO), os.environ.get("PYTHONPATH")]))}
    return launch_server(policy_path, *(["--compile"] if compiled else []), env=env)


def percentiles(values) -> dict[str, float]:
    v = np.asarray(values, dtype=np.float64)
    return {"count": int(v.size), "p50": float(np.percentile(v, 50)), "p99": float(np.percentile(v, 99)),
            "max": float(v.max())} if v.size else {"count": 0}


# --- (3) the robot's loop: observation history -> action queue (server query per chunk) -> env.step -------

def run_episodes(args, port: int) -> dict:
    env = make_robomimic_env("lift", max_episode_steps=args.max_steps, seed=args.seed)
    successes, lengths, server_ms = [], [], []
    with PolicyClient("127.0.0.1", port) as client:
        obs_shape = client.metadata["observation"]["shape"]
        print(f"server: observation {obs_shape} -> action chunk {client.metadata['action']['shape']}, "
              f"{client.metadata['solver']} x {client.metadata['num_steps']} steps")
        history = ObservationHistory(obs_shape[0])
        queue = ActionQueue(client, action_steps=args.action_steps, temporal_ensemble_coef=args.temporal_ensemble,
                            deterministic=True)
        for episode in range(args.episodes):
            td = env.reset()
            window = history.reset(td["observation"].numpy())
            queue.reset()
            success, step = False, 0
            for step in range(1, args.max_steps + 1):  # bounded: the env also truncates at max_steps
                queries = queue.num_queries
                action = queue(window)
                if queue.num_queries > queries:
                    server_ms.append(queue.last_reply["server_timing"]["total_ms"])
                td = env.step(td.set("action", torch.as_tensor(action)))["next"]
                window = history.append(td["observation"].numpy())
                success = bool(td["success"].item())
                if bool(td["done"].item()):
                    break
            successes.append(success)
            lengths.append(step)
            print(f"episode {episode}: {'success' if success else 'no success'} after {step} steps")
        latencies = queue.latencies_ms
    env.close()
    result = {"episodes": args.episodes, "success_rate": float(np.mean(successes)), "episode_lengths": lengths,
              "chunk_queries": len(latencies), "chunk_latency_ms": percentiles(latencies),
              "server_total_ms": percentiles(server_ms), "action_steps": args.action_steps,
              "temporal_ensemble": args.temporal_ensemble}
    lat, srv = result["chunk_latency_ms"], result["server_total_ms"]
    print(f"per-chunk latency (client round trip, {lat['count']} queries): p50 {lat['p50']:.2f} ms, "
          f"p99 {lat['p99']:.2f} ms, max {lat['max']:.2f} ms; server's share p50 {srv['p50']:.2f} ms")
    print(f"success rate {result['success_rate']:.2f} over {args.episodes} episodes")
    return result


def main(argv=None) -> dict:
    args = parse_args(argv)
    torch.set_num_threads(1)
    policy_path = args.policy if args.policy is not None else train_policy(args)
    policy = load_policy(policy_path)  # fails here, with the reason, on a file the server could not serve
    if len(policy.action_shape) != 2 or len(policy.observation_shape) != 2:
        raise SystemExit(f"{policy_path}: expected a chunked policy with observation history (observation "
                         f"[obs_steps, dim] -> action [horizon, dim]), got {policy!r}")
    server, port = start_server(policy_path, args.compile)
    try:
        result = run_episodes(args, port)
    finally:
        server.send_signal(signal.SIGTERM)
        server.wait(30)
    if args.json:
        args.json.write_text(json.dumps({**result, "policy": str(policy_path)}, indent=2))
    return result


if __name__ == "__main__":
    main()
