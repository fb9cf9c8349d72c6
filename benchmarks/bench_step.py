"""One training step and sampling of this project against a raw-PyTorch floor and the authors' code,
interleaved in one run, at 1 and 2 threads (issue 14, item 3). docs/benchmarks.md has the results.

Groups of cases, each served by its own child process (so the authors' code runs in its own
environment) and all timed round-robin, one call of every case of every group per round, the order
reversed every other round: a change of machine load hits every case alike, and the ratios are ratios
of medians.

- ``project``: this checkout's EDP iteration and CDP iteration (``EDPLoss`` forward, one backward, fused
  Adam, soft update; hopper sizes: observation 11, action 3, batch 256, DQL MLP 3 x 256, twin Q
  3 x 256 LayerNorm + Mish, 15 DPM-Solver++(2M) target steps), the DBC step with and without the default
  contraction term (Robomimic lift low-dim sizes: observation 2 x 19, action 7, batch 512, the residual
  MLP of width 512), and ``actor.sample`` for one state and 10 states x 100 candidates (hopper sizes).
- ``floor``: the same in raw PyTorch (``benchmarks/raw_floor.py``: same networks, same network calls).
- ``baseline`` (``--baseline-src PATH``): the project's cases from another checkout (e.g. before a change).
- ``authors`` (``--authors-python``, ``--authors-src``, or ``CDP_AUTHORS_PYTHON`` / ``CDP_AUTHORS_SRC``):
  the authors' code (``benchmarks/authors_worker.py``), skipped with a message when not given.

``--section contraction`` times instead the contraction term's settings (batch sub-sampling, power
iterations, estimator, amortisation) against the plain DBC step at the D4RL (hopper) and Robomimic sizes, and a
few of them at CDP-Unet's (the imitation example's UNet over 16-step chunks; ``SIZE_SETTINGS``).

    python benchmarks/bench_step.py --out benchmarks/results_step.json \\
        --authors-python /work/bench-authors/.venv/bin/python --authors-src /work/bench-authors/src
    python benchmarks/bench_step.py --section contraction --out benchmarks/results_contraction.json
"""
from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import subprocess
import sys
import time

HERE = os.path.dirname(os.path.abspath(__file__))
REPO = os.path.dirname(HERE)

#: issue 14's targets (ratios at the same thread count)
TARGETS = {"authors_over_project_iteration": 1.5, "project_over_floor_iteration": 1.05,
           "authors_over_project_sampling": 2.0, "contraction_over_base": 1.25}

HOPPER = dict(obs_dim=11, action_dim=3, batch=256)
LIFT = dict(obs_shape=(2, 19), action_dim=7, batch=512)


# --- the cases (run inside a worker) ----------------------------------------------------------------------

def _edp_batch(torch, TensorDict, obs_dim, action_dim, batch, seed=0):
    g = torch.Generator().manual_seed(seed)
    return TensorDict({
        "observation": torch.randn(batch, obs_dim, generator=g),
        "action": torch.rand(batch, action_dim, generator=g) * 2 - 1,
        "next": {"observation": torch.randn(batch, obs_dim, generator=g),
                 "reward": torch.randn(batch, 1, generator=g),
                 "done": torch.zeros(batch, 1, dtype=torch.bool),
                 "terminated": torch.zeros(batch, 1, dtype=torch.bool)},
    }, [batch])


#: ContractionConfig field -> the keyword argument losses took before ContractionConfig (a --baseline-src checkout)
_OLD_CONTRACTION_KWARGS = {"coef": "contraction_coef", "type": "contraction_type", "threshold": "contraction_threshold",
                           "time_fraction": "contraction_time_fraction", "batch_size": "contraction_batch_size",
                           "estimator": "contraction_estimator", "num_power_iterations": "num_power_iterations",
                           "num_probes": "num_probes"}


def _contraction_kwargs(loss_cls, settings: dict) -> dict:
    """``contraction=settings``, or the old per-field keyword arguments for a loss from before ContractionConfig."""
    import inspect

    if "contraction" in inspect.signature(loss_cls).parameters:
        return {"contraction": settings}
    return {_OLD_CONTRACTION_KWARGS[k]: v for k, v in settings.items()}


#: the samples the authors' CDP iteration penalises on average: those of its batch whose time falls in the late 10%
#: (``scripts/cdp_rl.py``: ``low_t_mask = t < 0.1 T``), where the project maps every sample's time into that window
AUTHORS_PENALISED = round(0.1 * HOPPER["batch"])


def project_edp(contraction: bool, seed: int = 0, batch_size: int | None = None, check_values: bool = False,
                compiled: bool = False):
    """The update of ``examples/offline_rl/edp_cdp.py`` (EDP, or CDP with the default term; ``batch_size``: the
    term on that many samples only). ``check_values=False`` as in the example, whose replay buffer checks every
    value at load; ``True``: the loss's per-batch NaN / inf checks (the loss's default). ``compiled``: the actor's
    backbone and the Q ensemble through ``torch.compile`` (``compile.networks=true`` in the example)."""
    import inspect

    import torch
    from tensordict import TensorDict
    from torchrl.objectives import group_optimizers

    from torchrl_cdp import ContractiveDiffusionActor
    from torchrl_cdp.modules import make_qvalue_network
    from torchrl_cdp.objectives import EDPLoss
    try:
        from torchrl_cdp.objectives.utils import SoftUpdate
    except ImportError:  # a baseline checkout from before it
        from torchrl.objectives import SoftUpdate

    torch.manual_seed(seed)
    o, a, b = HOPPER["obs_dim"], HOPPER["action_dim"], HOPPER["batch"]
    actor = ContractiveDiffusionActor(a, o, num_steps=15, prediction="sample", action_low=-1.0, action_high=1.0,
                                      denoiser_kwargs=dict(hidden_dim=256))
    settings = dict(coef=0.1 if contraction else 0.0, time_fraction=0.1)
    if batch_size is not None:
        settings["batch_size"] = batch_size
    extra = {"check_values": check_values} if "check_values" in inspect.signature(EDPLoss).parameters else {}
    loss = EDPLoss(actor, make_qvalue_network(o, a, hidden_dim=256), eta=1.0,
                   **_contraction_kwargs(EDPLoss, settings), **extra)
    loss.make_value_estimator(gamma=0.99)
    if compiled:
        actor.compile_denoiser()
        loss.qvalue_network.module.compile_ensemble()
    updater = SoftUpdate(loss, tau=0.005)
    optimizer = group_optimizers(
        torch.optim.Adam(list(loss.actor_network_params.values(True, True)), lr=3e-4, fused=True),
        torch.optim.Adam(list(loss.qvalue_network_params.values(True, True)), lr=3e-4, fused=True))
    batch = _edp_batch(torch, TensorDict, o, a, b, seed)

    def fn():
        out = loss(batch)
        (out["loss_actor"] + out["loss_qvalue"]).backward()
        optimizer.step()
        optimizer.zero_grad(set_to_none=True)
        updater.step()

    return fn


def project_dbc(contraction: dict | None, size: dict = LIFT, denoiser: str = "residual_mlp", seed: int = 0,
                cycle: int | None = None, compiled: bool = False):
    """``DBCLoss`` forward, backward, fused Adam (``contraction``: ContractionConfig fields, or None); ``cycle``
    steps per call (default: the term's ``every``), reported per step; ``compiled``: the backbone through
    ``torch.compile`` (the contraction term eager)."""
    import math

    import torch
    from tensordict import TensorDict

    from torchrl_cdp import ContractiveDiffusionActor, DBCLoss

    torch.manual_seed(seed)
    obs_shape = size.get("obs_shape", (size.get("obs_dim"),))
    action_shape = tuple(size.get("action_shape", (size.get("action_dim"),)))
    actor = ContractiveDiffusionActor(action_shape if len(action_shape) > 1 else action_shape[0],
                                      obs_shape if len(obs_shape) > 1 else obs_shape[0],
                                      denoiser_type=denoiser, action_low=-1.0, action_high=1.0,
                                      **size.get("actor_kwargs", {}))
    if compiled:
        actor.compile_denoiser()
    loss = DBCLoss(actor, **_contraction_kwargs(DBCLoss, contraction or {}))
    optim = torch.optim.Adam(loss.parameters(), lr=3e-4, fused=True)
    g = torch.Generator().manual_seed(seed)
    batch = TensorDict({"observation": torch.randn(size["batch"], *obs_shape, generator=g),
                        "action": torch.rand(size["batch"], *action_shape, generator=g) * 2 - 1},
                       [size["batch"]])
    assert math.prod(obs_shape) > 0

    def step():
        out = loss(batch)
        optim.zero_grad(set_to_none=True)
        (out["loss_diffusion"] + out["loss_contraction"]).backward()
        optim.step()

    # an amortised term (``every = k``) is computed on one step in k: one call runs a whole cycle of k steps,
    # and the worker reports its time per step
    every = cycle or (contraction or {}).get("every", 1)
    if every == 1:
        return step

    def fn():
        for _ in range(every):
            step()

    fn.steps_per_call = every
    return fn


def project_sample(states: int, candidates: int | None, seed: int = 0, compiled: bool = False):
    import torch

    from torchrl_cdp import ContractiveDiffusionActor

    torch.manual_seed(seed)
    actor = ContractiveDiffusionActor(HOPPER["action_dim"], HOPPER["obs_dim"], num_steps=15, prediction="sample",
                                      action_low=-1.0, action_high=1.0).eval()
    if compiled:
        actor.compile_denoiser()
    obs = torch.randn(HOPPER["obs_dim"]) if states == 1 else torch.randn(states, HOPPER["obs_dim"])

    def fn():
        with torch.inference_mode():
            return actor.sample(obs, num_samples=candidates)

    return fn


def floor_cases() -> dict:
    sys.path.insert(0, HERE)
    import raw_floor
    from torchrl_cdp.contraction import ContractionConfig

    o, a, b = HOPPER["obs_dim"], HOPPER["action_dim"], HOPPER["batch"]
    edp_contraction = ContractionConfig(coef=0.1, time_fraction=0.1)
    dbc_contraction = ContractionConfig(coef=1.0)
    return {
        "edp": lambda: raw_floor.edp_iteration(o, a, b),
        "cdp": lambda: raw_floor.edp_iteration(o, a, b, contraction=edp_contraction),
        "cdp_26": lambda: raw_floor.edp_iteration(o, a, b, contraction=edp_contraction.replace(
            batch_size=AUTHORS_PENALISED)),
        "dbc": lambda: raw_floor.dbc_step(LIFT["obs_shape"], LIFT["action_dim"], LIFT["batch"]),
        "dbc_contraction": lambda: raw_floor.dbc_step(LIFT["obs_shape"], LIFT["action_dim"], LIFT["batch"],
                                                      contraction=dbc_contraction),
        "sample_1": lambda: raw_floor.sampler(o, a, 1, 1),
        "sample_10x100": lambda: raw_floor.sampler(o, a, 10, 100),
        # the same with every plain network call through torch.compile (the contraction term eager)
        "edp_compiled": lambda: raw_floor.edp_iteration(o, a, b, compiled=True),
        "cdp_compiled": lambda: raw_floor.edp_iteration(o, a, b, contraction=edp_contraction, compiled=True),
        "cdp_26_compiled": lambda: raw_floor.edp_iteration(o, a, b, contraction=edp_contraction.replace(
            batch_size=AUTHORS_PENALISED), compiled=True),
        "dbc_compiled": lambda: raw_floor.dbc_step(LIFT["obs_shape"], LIFT["action_dim"], LIFT["batch"], compiled=True),
        "sample_1_compiled": lambda: raw_floor.sampler(o, a, 1, 1, compiled=True),
        "sample_10x100_compiled": lambda: raw_floor.sampler(o, a, 10, 100, compiled=True),
    }


#: the cases timed with ``torch.compile``d networks (``ContractiveDiffusionActor.compile_denoiser``,
#: ``QValueMLP.compile_ensemble``), each against the eager case of the same name without the suffix
COMPILED_CASES = ("edp_compiled", "cdp_compiled", "cdp_26_compiled", "dbc_compiled", "sample_1_compiled",
                  "sample_10x100_compiled")


def project_cases() -> dict:
    from torchrl_cdp import ContractiveDiffusionActor

    compiled = {
        "edp_compiled": lambda: project_edp(False, compiled=True),
        "cdp_compiled": lambda: project_edp(True, compiled=True),
        "cdp_26_compiled": lambda: project_edp(True, batch_size=AUTHORS_PENALISED, compiled=True),
        "dbc_compiled": lambda: project_dbc(None, compiled=True),
        "sample_1_compiled": lambda: project_sample(1, None, compiled=True),
        "sample_10x100_compiled": lambda: project_sample(10, 100, compiled=True),
    } if hasattr(ContractiveDiffusionActor, "compile_denoiser") else {}  # a baseline checkout from before it
    return {**compiled, **_eager_project_cases()}


def _eager_project_cases() -> dict:
    return {
        "edp": lambda: project_edp(False),
        "cdp": lambda: project_edp(True),
        "cdp_26": lambda: project_edp(True, batch_size=AUTHORS_PENALISED),
        # the loss's default: NaN / inf checks of every batch (a host read each); not in the floor
        "edp_checked": lambda: project_edp(False, check_values=True),
        "dbc": lambda: project_dbc(None),
        "dbc_contraction": lambda: project_dbc(dict(coef=1.0)),
        "sample_1": lambda: project_sample(1, None),
        "sample_10x100": lambda: project_sample(10, 100),
    }


#: settings of the contraction term tried against the base step (ContractionConfig fields)
CONTRACTION_SETTINGS = {
    "default": {},
    "batch 64": dict(batch_size=64),
    "batch 32": dict(batch_size=32),
    "batch 16": dict(batch_size=16),
    "matrix_free": dict(estimator="matrix_free"),
    "matrix_free, 1 power iteration": dict(estimator="matrix_free", num_power_iterations=1),
    "matrix_free, 1 power iteration, batch 32": dict(estimator="matrix_free", num_power_iterations=1, batch_size=32),
    "matrix_free, 1 power iteration, batch 16": dict(estimator="matrix_free", num_power_iterations=1, batch_size=16),
    "every 4": dict(every=4),
    "every 16": dict(every=16),
    "batch 32, every 4": dict(batch_size=32, every=4),
    "batch 16, every 4": dict(batch_size=16, every=4),
    "step_map (the default before frobenius_x0)": dict(type="step_map"),
    "chain, batch 16": dict(type="chain", batch_size=16),
    "end_to_end, batch 8, 1 power iteration": dict(type="end_to_end", batch_size=8, num_power_iterations=1),
}
#: CDP-Unet at the imitation example's CPU sizes (examples/imitation: algo=cdp_unet on PickPlaceCan low-dim):
#: observation 2 x 23, 16-step chunks of 7-D actions, batch 256, UNet 32/64/128 (kernel 5, 8 groups, step
#: embedding 32), cosine schedule, 100 uniform DDPM steps
CAN_UNET = dict(obs_shape=(2, 23), action_shape=(16, 7), batch=256,
                actor_kwargs=dict(schedule="cosine", solver="ddpm", num_steps=100, time_spacing="uniform",
                                  denoiser_kwargs=dict(down_dims=(32, 64, 128), kernel_size=5, n_groups=8,
                                                       step_embed_dim=32)))
CONTRACTION_SIZES = {
    "d4rl": (dict(obs_dim=HOPPER["obs_dim"], action_dim=HOPPER["action_dim"], batch=HOPPER["batch"]), "dql_mlp"),
    "robomimic": (LIFT, "residual_mlp"),
    "unet": (CAN_UNET, "unet"),
}
#: the sizes whose default term is also timed with compiled networks (``compile_denoiser``)
COMPILED_SIZES = ("d4rl", "robomimic", "unet")
#: the settings timed at a size (default: every one); the UNet's chain forms would cost minutes per step
SIZE_SETTINGS = {"unet": ("default", "batch 16", "every 4", "batch 32, every 4", "batch 16, every 4",
                          "matrix_free, 1 power iteration, batch 16", "step_map (the default before frobenius_x0)")}


#: an amortised setting (``every = k``) is timed over cycles of k consecutive steps, per step, against the base
#: step timed the same way (consecutive steps run faster than one step between other cases: warm caches)
CYCLES = sorted({s["every"] for s in CONTRACTION_SETTINGS.values() if s.get("every", 1) > 1})


def _base_name(size_name: str, every: int = 1) -> str:
    return f"{size_name}: base" if every == 1 else f"{size_name}: base, per step over {every} steps"


def contraction_cases() -> dict:
    cases = {}
    for size_name, (size, denoiser) in CONTRACTION_SIZES.items():
        cases[f"{size_name}: base"] = lambda size=size, denoiser=denoiser: project_dbc(None, size, denoiser)
        settings = {name: kwargs for name, kwargs in CONTRACTION_SETTINGS.items()
                    if name in SIZE_SETTINGS.get(size_name, CONTRACTION_SETTINGS)}
        for k in (k for k in CYCLES if any(s.get("every", 1) == k for s in settings.values())):
            cases[_base_name(size_name, k)] = lambda size=size, denoiser=denoiser, k=k: project_dbc(
                None, size, denoiser, cycle=k)
        for name, kwargs in settings.items():
            cases[f"{size_name}: {name}"] = lambda kwargs=kwargs, size=size, denoiser=denoiser: project_dbc(
                dict(coef=1.0, **kwargs), size, denoiser)
        if size_name in COMPILED_SIZES:  # the default term and its base step with compiled networks
            cases[f"{size_name}: base, compiled"] = lambda size=size, denoiser=denoiser: project_dbc(
                None, size, denoiser, compiled=True)
            cases[f"{size_name}: default, compiled"] = lambda size=size, denoiser=denoiser: project_dbc(
                dict(coef=1.0), size, denoiser, compiled=True)
    return cases


def serve(group: str, threads: int, only: list[str] | None = None) -> None:
    """Worker loop: build ``group``'s cases (those in ``only``, if given), then time one call per
    ``run NAME`` line."""
    import torch
    torch.set_num_threads(threads)
    builders = {"project": project_cases, "floor": floor_cases, "contraction": contraction_cases}
    cases = {name: build() for name, build in builders[group]().items() if not only or name in only}
    import torchrl_cdp
    print("ready " + json.dumps({"cases": list(cases), "torch": torch.__version__, "threads": torch.get_num_threads(),
                                 "package": os.path.dirname(torchrl_cdp.__file__)}), flush=True)
    for line in sys.stdin:
        cmd = line.rstrip("\n").split(" ", 1)
        if cmd[0] != "run":
            break
        fn = cases[cmd[1]]
        per = getattr(fn, "steps_per_call", 1)  # a case timing a cycle of steps reports the time per step
        cpu, start = time.process_time(), time.perf_counter()
        fn()
        print(f"ms {1e3 * (time.perf_counter() - start) / per} {1e3 * (time.process_time() - cpu) / per}", flush=True)


# --- the driver ---------------------------------------------------------------------------------------

class Worker:
    """A child process serving one group of cases."""

    def __init__(self, label: str, argv: list[str], env: dict | None = None):
        self.label = label
        self.proc = subprocess.Popen(argv, stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True,
                                     env={**os.environ, **(env or {})}, bufsize=1)
        line = self.proc.stdout.readline()
        while line and not line.startswith("ready "):
            line = self.proc.stdout.readline()
        if not line:
            raise RuntimeError(f"worker {label} ({' '.join(argv)}) exited before it was ready")
        self.info = json.loads(line[len("ready "):])
        self.cases = self.info["cases"]

    def run(self, name: str) -> tuple[float, float]:
        """Wall-clock and CPU (process) milliseconds of one call of ``name``."""
        self.proc.stdin.write(f"run {name}\n")
        self.proc.stdin.flush()
        line = self.proc.stdout.readline()
        while line and not line.startswith("ms "):
            line = self.proc.stdout.readline()
        if not line:
            raise RuntimeError(f"worker {self.label} died while running {name}")
        wall, cpu = line.split()[1:3]
        return float(wall), float(cpu)

    def close(self) -> None:
        try:
            self.proc.stdin.write("quit\n")
            self.proc.stdin.close()
        except (BrokenPipeError, ValueError):
            pass
        self.proc.wait(timeout=60)


def project_worker(group: str, threads: int, src: str = REPO, only: list[str] | None = None) -> Worker:
    env = {"PYTHONPATH": src, "OMP_NUM_THREADS": str(threads), "MKL_NUM_THREADS": str(threads)}
    argv = [sys.executable, os.path.join(HERE, "bench_step.py"), "--worker", group, "--threads", str(threads)]
    return Worker(group if src == REPO else f"baseline {group}", argv + (["--cases", *only] if only else []), env)


def authors_worker(python: str, src: str, threads: int, only: list[str] | None = None) -> Worker:
    env = {"OMP_NUM_THREADS": str(threads), "MKL_NUM_THREADS": str(threads), "PYTHONPATH": ""}
    argv = [python, os.path.join(HERE, "authors_worker.py"), "--src", src, "--threads", str(threads)]
    return Worker("authors", argv + (["--cases", *only] if only else []), env)


def stats(ms: list[float]) -> dict:
    if not ms:
        return {"n": 0, "median_ms": float("nan"), "p25_ms": float("nan"), "p75_ms": float("nan")}
    q = statistics.quantiles(ms, n=4) if len(ms) > 1 else [ms[0]] * 3
    return {"n": len(ms), "median_ms": statistics.median(ms), "p25_ms": q[0], "p75_ms": q[2]}


def interleave(workers: list[Worker], warmup: int, repeats: int) -> tuple[dict, dict]:
    """``{(group, case): [ms, ...]}`` of wall-clock and of CPU time, over ``repeats`` rounds after
    ``warmup`` untimed ones."""
    order = [(w, c) for w in workers for c in w.cases]
    wall = {(w.label, c): [] for w, c in order}
    cpu = {(w.label, c): [] for w, c in order}
    for r in range(warmup + repeats):
        for w, c in (order if r % 2 == 0 else order[::-1]):
            ms_wall, ms_cpu = w.run(c)
            if r >= warmup:
                wall[(w.label, c)].append(ms_wall)
                cpu[(w.label, c)].append(ms_cpu)
        print(f"  round {r + 1}/{warmup + repeats}", file=sys.stderr, flush=True)
    return wall, cpu


def machine_info() -> dict:
    cpu = "unknown"
    try:
        with open("/proc/cpuinfo") as f:
            cpu = next((line.split(":", 1)[1].strip() for line in f if line.startswith("model name")), cpu)
    except OSError:
        pass
    import torch
    return {"cpu": cpu, "cores": os.cpu_count(), "python": platform.python_version(), "torch": torch.__version__,
            "loadavg_start": os.getloadavg(), "date": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime())}


def _ratio(times: dict, num: tuple, den: tuple):
    a, b = times.get(num), times.get(den)
    if not a or not b:
        return None
    return statistics.median(a) / statistics.median(b)


def checks_main(times: dict) -> dict:
    """Each target of issue 14 as ``{value, target, met}`` (None where a group is missing)."""
    out = {}

    def check(name, value, target, larger_is_better):
        if value is not None:
            met = None if target is None else (value >= target if larger_is_better else value <= target)
            out[name] = {"value": value, "target": target, "met": met}

    for case in ("edp", "cdp"):
        check(f"authors/project {case}", _ratio(times, ("authors", case), ("project", case)),
              TARGETS["authors_over_project_iteration"], True)
        check(f"project/floor {case}", _ratio(times, ("project", case), ("floor", case)),
              TARGETS["project_over_floor_iteration"], False)
    # the same Jacobian work as the authors' CDP: the term on their expected number of penalised samples
    check("authors cdp/project cdp_26", _ratio(times, ("authors", "cdp"), ("project", "cdp_26")),
          TARGETS["authors_over_project_iteration"], True)
    check("project/floor cdp_26", _ratio(times, ("project", "cdp_26"), ("floor", "cdp_26")),
          TARGETS["project_over_floor_iteration"], False)
    for case in ("sample_1", "sample_10x100"):
        check(f"authors/project {case}", _ratio(times, ("authors", case), ("project", case)),
              TARGETS["authors_over_project_sampling"], True)
        check(f"project/floor {case}", _ratio(times, ("project", case), ("floor", case)), None, False)
    # compiled networks: the authors' eager code against the project's compiled case (what a user of either gets),
    # the floor compiled the same way, and the gain over the project's own eager case
    for case in COMPILED_CASES:
        eager = case[: -len("_compiled")]
        authors = "cdp" if eager == "cdp_26" else eager  # cdp_26: the authors' CDP's amount of Jacobian work
        iteration = eager in ("edp", "cdp", "cdp_26")
        target = (TARGETS["authors_over_project_sampling"] if eager.startswith("sample")
                  else TARGETS["authors_over_project_iteration"] if iteration else None)
        check(f"authors {authors}/project {case}" if authors != eager else f"authors/project {case}",
              _ratio(times, ("authors", authors), ("project", case)), target, True)
        check(f"project/floor {case}", _ratio(times, ("project", case), ("floor", case)),
              TARGETS["project_over_floor_iteration"] if iteration else None, False)
        check(f"project {eager}/{case}", _ratio(times, ("project", eager), ("project", case)), None, True)
    check("project dbc_contraction/dbc", _ratio(times, ("project", "dbc_contraction"), ("project", "dbc")),
          TARGETS["contraction_over_base"], False)
    check("project cdp/edp", _ratio(times, ("project", "cdp"), ("project", "edp")),
          TARGETS["contraction_over_base"], False)
    check("project edp_checked/edp", _ratio(times, ("project", "edp_checked"), ("project", "edp")), None, False)
    return out


def checks_contraction(times: dict) -> dict:
    out = {}
    for size_name in CONTRACTION_SIZES:
        for name, setting in CONTRACTION_SETTINGS.items():
            base = _base_name(size_name, setting.get("every", 1))
            value = _ratio(times, ("contraction", f"{size_name}: {name}"), ("contraction", base))
            if value is not None:
                out[f"{size_name}: {name} / {base.split(': ', 1)[1]}"] = {"value": value, "target": TARGETS["contraction_over_base"],
                                                     "met": value <= TARGETS["contraction_over_base"]}
        for num, den, target in (("default, compiled", "base, compiled", TARGETS["contraction_over_base"]),
                                 ("default, compiled", "base", TARGETS["contraction_over_base"]),
                                 ("default", "default, compiled", None)):
            value = _ratio(times, ("contraction", f"{size_name}: {num}"), ("contraction", f"{size_name}: {den}"))
            if value is not None:
                out[f"{size_name}: {num} / {den}"] = {"value": value, "target": target,
                                                      "met": None if target is None else value <= target}
    return out


def print_tables(result: dict) -> None:
    def met(c):
        return "-" if c["met"] is None else ("met" if c["met"] else "MISSED")

    for block in result["runs"]:
        print(f"\n### {block['threads']} thread(s), {block['repeats']} interleaved rounds")
        print("| group | case | wall ms median (p25-p75) | CPU ms median (p25-p75) |\n|---|---|---|---|")
        for r in block["rows"]:
            print(f"| {r['group']} | {r['case']} | {r['median_ms']:.2f} ({r['p25_ms']:.2f}-{r['p75_ms']:.2f}) | "
                  f"{r['cpu_median_ms']:.2f} ({r['cpu_p25_ms']:.2f}-{r['cpu_p75_ms']:.2f}) |")
        print("\n| check | wall ratio | CPU ratio | target | met (wall / CPU) |\n|---|---|---|---|---|")
        for name, c in block["checks"].items():
            c_cpu = block["checks_cpu"][name]
            target = c["target"] if c["target"] is not None else "-"
            print(f"| {name} | {c['value']:.3f} | {c_cpu['value']:.3f} | {target} | {met(c)} / {met(c_cpu)} |")


def main(argv=None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--section", choices=["main", "contraction"], default="main")
    parser.add_argument("--threads", type=int, nargs="+", default=[1, 2], help="thread counts (default 1 2)")
    parser.add_argument("--warmup", type=int, default=3)
    parser.add_argument("--repeats", type=int, default=15, help="interleaved rounds per thread count")
    parser.add_argument("--authors-python", default=os.environ.get("CDP_AUTHORS_PYTHON"),
                        help="python of the environment with the authors' code (docs/benchmarks.md); "
                             "default $CDP_AUTHORS_PYTHON; skipped when unset")
    parser.add_argument("--authors-src", default=os.environ.get("CDP_AUTHORS_SRC"),
                        help="clone of aminabyaneh/contractive-diffusion-policy; default $CDP_AUTHORS_SRC")
    parser.add_argument("--baseline-src", default=None, help="another checkout of this project to time too")
    parser.add_argument("--no-floor", action="store_true", help="skip the raw-PyTorch floor")
    parser.add_argument("--cases", nargs="+", default=None, help="time only these cases (e.g. edp sample_1)")
    parser.add_argument("--out", default=None, help="write the results as JSON")
    parser.add_argument("--show", default=None, help="print the tables of a results JSON and exit")
    parser.add_argument("--worker", default=None, help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    if args.show:
        with open(args.show) as f:
            result = json.load(f)
        print_tables(result)
        return result
    if args.worker:
        serve(args.worker, args.threads[0], args.cases)
        return {}
    authors = bool(args.authors_python and args.authors_src)
    if args.section == "main" and not authors:
        print("authors' code: skipped (give --authors-python and --authors-src, or set CDP_AUTHORS_PYTHON and "
              "CDP_AUTHORS_SRC; docs/benchmarks.md says how to install it)", file=sys.stderr)
    result = {"machine": machine_info(), "args": {k: v for k, v in vars(args).items() if k != "worker"},
              "targets": TARGETS, "runs": []}
    start = time.perf_counter()
    for threads in args.threads:
        only = args.cases
        if args.section == "contraction":
            workers = [project_worker("contraction", threads, only=only)]
        else:
            workers = [project_worker("project", threads, only=only)]
            if not args.no_floor:
                workers.append(project_worker("floor", threads, only=only))
            if args.baseline_src:
                workers.append(project_worker("project", threads, os.path.abspath(args.baseline_src), only=only))
            if authors:
                workers.append(authors_worker(args.authors_python, os.path.abspath(args.authors_src), threads, only))
        try:
            print(f"{threads} thread(s): {', '.join(w.label for w in workers)}", file=sys.stderr, flush=True)
            times, cpu_times = interleave(workers, args.warmup, args.repeats)
        finally:
            for w in workers:
                w.close()
        rows = [{"group": g, "case": c, **stats(ms), **{f"cpu_{k}": v for k, v in stats(cpu_times[(g, c)]).items()}}
                for (g, c), ms in times.items()]
        check = checks_contraction if args.section == "contraction" else checks_main
        result["runs"].append({"threads": threads, "repeats": args.repeats, "rows": rows, "checks": check(times),
                               "checks_cpu": check(cpu_times), "workers": {w.label: w.info for w in workers}})
    result["machine"]["loadavg_end"] = os.getloadavg()
    result["machine"]["wall_s"] = time.perf_counter() - start
    print_tables(result)
    if args.out:
        tmp = args.out + ".tmp"
        with open(tmp, "w") as f:
            json.dump(result, f, indent=2)
        os.replace(tmp, args.out)
        print(f"wrote {args.out}")
    return result


if __name__ == "__main__":
    main()
