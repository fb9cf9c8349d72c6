"""The authors' code, timed on request of ``bench_step.py``: run in the authors' own environment.

This script imports nothing of this project. It needs CleanDiffuser and the authors' repository
(contractive-diffusion-policy, for ``source/``), installed in a separate virtual environment as
``docs/benchmarks.md`` describes; ``bench_step.py --authors-python ... --authors-src ...`` starts it
as a child process and asks it, round by round, to time one call of a case, so that the authors'
cases are interleaved with the project's.

Each case is one step as the authors' scripts write it (``scripts/cdp_rl.py``, ``scripts/cdp_il_lowdim.py``),
on a fixed random batch instead of a data loader, without logging:

- ``edp``: critic update (twin ``DQLCritic``, target from 15 ``ode_dpmsolver++_2M`` steps of the EMA
  actor, ``DQLMlp``), then the actor update (diffusion loss + EDP's one-step Q term), cosine LR
  schedulers, EMA / target updates every 5 steps. Their script calls ``compute_contractive_loss``
  on the late-10% samples even when every contraction weight is 0; this row skips it (plain EDP).
- ``cdp``: the same with the contraction term on the late-10% samples (``loss_type="jacobian"``).
- ``dbc``: ``agent.update`` of their ``DiscreteDiffusionSDE`` (``PearceMlp`` 512 + ``PearceObsCondition``,
  Robomimic lift sizes), with ``compute_contractive_loss`` replaced by zeros (their ``loss()`` computes
  the Jacobian on every call, even with ``loss_type="none"``); ``dbc_as_shipped`` keeps it.
- ``dbc_jacobian``: their CDP step, ``loss_type="jacobian"``, ``jacobian_weight=0.1``.
- ``sample_1`` / ``sample_10x100``: ``DiscreteDiffusionSDE.sample`` (hopper ``DQLMlp``, 15 steps,
  ``ode_dpmsolver++_2M``, EMA model) for one state, and 10 states x 100 candidates.

Protocol (stdin / stdout, one line each): the worker prints ``ready <json case names>``; then
``run NAME`` -> ``ms <wall-clock ms> <CPU ms of the process>``; ``quit`` ends it.
"""
from __future__ import annotations

import argparse
import contextlib
import copy
import io
import json
import os
import sys
import time
import types


def _stub_torchvision() -> None:
    """CleanDiffuser imports torchvision at package import (for image encoders none of these cases
    use); where the installed torchvision does not load (PyPI's wheels need a CUDA torch), stand in
    empty modules for it."""
    try:
        import torchvision  # noqa: F401
        return
    except Exception:  # noqa: BLE001 - any failure to load it
        for name in list(sys.modules):
            if name == "torchvision" or name.startswith("torchvision."):
                del sys.modules[name]

    class _Any(types.ModuleType):
        def __getattr__(self, name):
            if name.startswith("__"):
                raise AttributeError(name)
            return _Any(f"{self.__name__}.{name}")

        def __call__(self, *args, **kwargs):
            raise RuntimeError("torchvision is not available in this environment")

    class _Finder:
        def find_spec(self, name, path=None, target=None):
            if name == "torchvision" or name.startswith("torchvision."):
                import importlib.machinery
                return importlib.machinery.ModuleSpec(name, self, is_package=True)
            return None

        def create_module(self, spec):
            module = _Any(spec.name)
            module.__path__ = []
            return module

        def exec_module(self, module):
            pass

    sys.meta_path.insert(0, _Finder())


def build_cases(src: str) -> dict:
    import numpy as np
    import torch
    import torch.nn.functional as F
    from torch.optim.lr_scheduler import CosineAnnealingLR

    _stub_torchvision()
    sys.path.insert(0, src)
    with contextlib.redirect_stdout(io.StringIO()):
        from cleandiffuser.diffusion import DiscreteDiffusionSDE
        from cleandiffuser.nn_condition import IdentityCondition, PearceObsCondition
        from cleandiffuser.nn_diffusion import DQLMlp, PearceMlp
        from cleandiffuser.utils import DQLCritic, FreezeModules, at_least_ndim
        import source.contractive_diffusion as authors_sde
        from source.contraction_loss import compute_contractive_loss

    cases = {}

    # --- EDP / CDP iteration, hopper sizes (scripts/cdp_rl.py; configs/cdp-rl/main.yaml) -----------------
    def edp_case(contraction: bool, seed: int = 0):
        torch.manual_seed(seed)
        np.random.seed(seed)
        obs_dim, act_dim, batch, diffusion_steps, t_frac = 11, 3, 256, 50, 0.1
        nn_diffusion = DQLMlp(obs_dim, act_dim, emb_dim=64, timestep_emb_type="positional")
        nn_condition = IdentityCondition(dropout=0.0)
        actor = DiscreteDiffusionSDE(nn_diffusion, nn_condition, predict_noise=False, optim_params={"lr": 3e-4},
                                     x_max=+1. * torch.ones((1, act_dim)), x_min=-1. * torch.ones((1, act_dim)),
                                     diffusion_steps=diffusion_steps, device="cpu")
        critic = DQLCritic(obs_dim, act_dim, hidden_dim=256)
        critic_target = copy.deepcopy(critic).requires_grad_(False).eval()
        critic_optim = torch.optim.Adam(critic.parameters(), lr=3e-4)
        actor_sched = CosineAnnealingLR(actor.optimizer, T_max=1_000_000)
        critic_sched = CosineAnnealingLR(critic_optim, T_max=1_000_000)
        actor.train()
        critic.train()
        g = torch.Generator().manual_seed(seed)
        obs, next_obs = torch.randn(batch, obs_dim, generator=g), torch.randn(batch, obs_dim, generator=g)
        act = torch.rand(batch, act_dim, generator=g) * 2 - 1
        rew = torch.randn(batch, 1, generator=g)
        tml = torch.zeros(batch, 1)
        prior = torch.zeros((batch, act_dim))
        step = [0]

        def fn():
            current_q1, current_q2 = critic(obs, act)
            next_act, _ = actor.sample(prior, solver="ode_dpmsolver++_2M", n_samples=batch, sample_steps=15,
                                       use_ema=True, temperature=1.0, condition_cfg=next_obs, w_cfg=1.0,
                                       requires_grad=False)
            with torch.no_grad():
                target_q = torch.min(*critic_target(next_obs, next_act))
                target_q = (rew + (1 - tml) * 0.99 * target_q).detach()
            critic_loss = F.mse_loss(current_q1, target_q) + F.mse_loss(current_q2, target_q)
            critic_optim.zero_grad()
            critic_loss.backward()
            critic_optim.step()

            bc_loss = actor.loss(act, obs)
            t = torch.randint(diffusion_steps, (batch,))
            eps = torch.randn_like(act)
            alpha, sigma = at_least_ndim(actor.alpha[t], act.dim()), at_least_ndim(actor.sigma[t], act.dim())
            noisy_act = alpha * act + sigma * eps
            condition_vec_cfg = actor.model["condition"](obs, None)
            pred_act = actor.model["diffusion"](noisy_act, t, condition_vec_cfg)
            with FreezeModules([critic, ]):
                q1_new_action, q2_new_action = critic(obs, pred_act)
            if np.random.uniform() > 0.5:
                q_loss = - q1_new_action.mean() / q2_new_action.abs().mean().detach()
            else:
                q_loss = - q2_new_action.mean() / q1_new_action.abs().mean().detach()
            low_t_mask = t < int(diffusion_steps * t_frac)
            if contraction and low_t_mask.any():
                loss_dict = compute_contractive_loss(
                    model=actor.model["diffusion"], xt=noisy_act[low_t_mask], t=t[low_t_mask],
                    condition=condition_vec_cfg[low_t_mask], lambda_contr=0.1, loss_type="jacobian",
                    num_power_iters=5)
                contraction_loss = 1.0 * loss_dict["jacobian_loss"]
            else:
                contraction_loss = torch.tensor(0.0)
            actor_loss = bc_loss + 1.0 * q_loss + contraction_loss
            actor.optimizer.zero_grad()
            actor_loss.backward()
            actor.optimizer.step()
            actor_sched.step()
            critic_sched.step()
            if step[0] % 5 == 0:
                if step[0] >= 1000:
                    actor.ema_update()
                for param, target_param in zip(critic.parameters(), critic_target.parameters()):
                    target_param.data.copy_(0.995 * param.data + (1 - 0.995) * target_param.data)
            step[0] += 1

        return fn

    cases["edp"] = edp_case(False)
    cases["cdp"] = edp_case(True)

    # --- DBC step, Robomimic lift low-dim sizes (scripts/cdp_il_lowdim.py, pearce_mlp) --------------------
    real_contractive_loss = authors_sde.compute_contractive_loss

    def no_contraction(model, xt, t, condition=None, **kwargs):
        zero = torch.zeros(())
        return {k: zero for k in ("jacobian_loss", "jacobian_norm", "eigen_max", "eigen_avg", "eigen_std")}

    def dbc_case(loss_type: str, jacobian_weight: float, skip_jacobian: bool, seed: int = 0):
        torch.manual_seed(seed)
        obs_dim, obs_steps, act_dim, batch = 19, 2, 7, 512
        nn_diffusion = PearceMlp(act_dim=act_dim, To=obs_steps, emb_dim=128, hidden_dim=512)
        nn_condition = PearceObsCondition(obs_dim=obs_dim, dropout=0.0)
        agent = authors_sde.DiscreteDiffusionSDE(
            nn_diffusion, nn_condition, predict_noise=False, optim_params={"lr": 1e-3}, diffusion_steps=50,
            device="cpu", eigen_weight=0.0, lambda_contr=0.1, jacobian_weight=jacobian_weight, loss_type=loss_type)
        g = torch.Generator().manual_seed(seed)
        condition = torch.randn(batch, obs_steps, obs_dim, generator=g)
        naction = torch.rand(batch, act_dim, generator=g) * 2 - 1

        def fn():
            authors_sde.compute_contractive_loss = no_contraction if skip_jacobian else real_contractive_loss
            try:
                agent.update(naction, condition)
            finally:
                authors_sde.compute_contractive_loss = real_contractive_loss

        return fn

    cases["dbc"] = dbc_case("none", 0.0, skip_jacobian=True)
    cases["dbc_as_shipped"] = dbc_case("none", 0.0, skip_jacobian=False)
    cases["dbc_jacobian"] = dbc_case("jacobian", 0.1, skip_jacobian=False)

    # --- sampling, hopper sizes -------------------------------------------------------------------------
    def sample_case(states: int, candidates: int, seed: int = 0):
        torch.manual_seed(seed)
        obs_dim, act_dim = 11, 3
        actor = DiscreteDiffusionSDE(DQLMlp(obs_dim, act_dim, emb_dim=64, timestep_emb_type="positional"),
                                     IdentityCondition(dropout=0.0), predict_noise=False,
                                     x_max=+1. * torch.ones((1, act_dim)), x_min=-1. * torch.ones((1, act_dim)),
                                     diffusion_steps=50, device="cpu")
        actor.eval()
        n = states * candidates
        obs = torch.randn(states, obs_dim).repeat_interleave(candidates, 0)
        prior = torch.zeros((n, act_dim))

        def fn():
            with torch.inference_mode():
                actor.sample(prior, solver="ode_dpmsolver++_2M", n_samples=n, sample_steps=15, use_ema=True,
                             temperature=1.0, condition_cfg=obs, w_cfg=1.0, requires_grad=False)

        return fn

    cases["sample_1"] = sample_case(1, 1)
    cases["sample_10x100"] = sample_case(10, 100)
    return cases


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--src", required=True, help="clone of the authors' contractive-diffusion-policy repository")
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--cases", nargs="+", default=None, help="serve only these cases")
    args = parser.parse_args()
    import torch
    torch.set_num_threads(args.threads)
    cases = build_cases(os.path.abspath(args.src))
    if args.cases:
        cases = {name: fn for name, fn in cases.items() if name in args.cases}
    out = sys.stdout
    out.write("ready " + json.dumps({"cases": list(cases), "torch": torch.__version__,
                                     "threads": torch.get_num_threads()}) + "\n")
    out.flush()
    for line in sys.stdin:
        cmd = line.split()
        if not cmd or cmd[0] == "quit":
            break
        if cmd[0] == "run":
            fn = cases[cmd[1]]
            with contextlib.redirect_stdout(io.StringIO()):
                cpu, start = time.process_time(), time.perf_counter()
                fn()
                elapsed, cpu = time.perf_counter() - start, time.process_time() - cpu
            out.write(f"ms {1e3 * elapsed} {1e3 * cpu}\n")
            out.flush()


if __name__ == "__main__":
    main()
