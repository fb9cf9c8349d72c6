"""A tiny seeded CPU training loop that checkpoints, can kill itself, and resumes.

Used by ``test/test_checkpoint.py``: a run killed with SIGKILL and resumed must end
bitwise equal to an uninterrupted one. It exercises everything an example script
checkpoints: model, EMA copy, Adam, cosine LR schedule, a TorchRL replay buffer
that keeps growing (storage, writer cursor), python / numpy / torch RNGs, a step
counter, a metric history, the log accumulators (rows averaged over ``log_every`` steps, not a
multiple of ``checkpoint_every``: a resumed run must log the rows an uninterrupted one does) and a
config.

    python test/_scripts/resume_train.py --dir RUN --out final.pt [--resume]
        [--kill-at-step 35] [--kill-in-save-at-step 50]
"""

import argparse
import os
import random
import signal

import numpy as np
import torch
from tensordict import TensorDict
from torch import nn
from torch.optim.swa_utils import AveragedModel, get_ema_multi_avg_fn
from torchrl.data import LazyTensorStorage, RandomSampler, TensorDictReplayBuffer

from torchrl_cdp import checkpoint
from torchrl_cdp.checkpoint import (
    CheckpointManager,
    RunningSums,
    get_rng_state,
    load_checkpoint,
    load_state_into,
    save_checkpoint,
    set_rng_state,
    state_of,
)

parser = argparse.ArgumentParser()
parser.add_argument("--dir", required=True)
parser.add_argument("--out", required=True)
parser.add_argument("--resume", action="store_true")
parser.add_argument("--kill-at-step", type=int, default=None)
parser.add_argument("--kill-in-save-at-step", type=int, default=None)
args = parser.parse_args()
config = {"seed": 0, "num_steps": 60, "checkpoint_every": 10, "log_every": 7, "batch_size": 16, "lr": 1e-2}

torch.set_num_threads(1)
torch.use_deterministic_algorithms(True)
random.seed(config["seed"])
np.random.seed(config["seed"])
torch.manual_seed(config["seed"])


def new_transitions(n: int) -> TensorDict:
    obs = torch.randn(n, 4)
    return TensorDict({"obs": obs, "target": obs.flip(-1).sin()}, batch_size=[n])


model = nn.Sequential(nn.Linear(4, 32), nn.Tanh(), nn.Dropout(0.1), nn.Linear(32, 4))
ema = AveragedModel(model, multi_avg_fn=get_ema_multi_avg_fn(0.9))
optimizer = torch.optim.Adam(model.parameters(), lr=config["lr"])
scheduler = torch.optim.lr_scheduler.CosineAnnealingLR(optimizer, T_max=config["num_steps"])
replay_buffer = TensorDictReplayBuffer(
    storage=LazyTensorStorage(256), sampler=RandomSampler(), batch_size=config["batch_size"]
)
replay_buffer.extend(new_transitions(128))

manager = CheckpointManager(args.dir, keep_last=2)
log_sums = RunningSums()  # the steps since the last logged row travel in the checkpoint
manager.register_state("log_sums", log_sums)
step, losses, logged = 0, [], []
resume_path = manager.resolve_resume(args.resume)
if resume_path is not None:
    state = load_checkpoint(resume_path)
    load_state_into(state, model=model, ema=ema, optimizer=optimizer, scheduler=scheduler,
                    replay_buffer=replay_buffer)
    assert state["config"] == config, "resuming with a different config"
    step, losses, logged = state["step"], list(state["losses"]), [list(row) for row in state["logged"]]
    manager.restore_registered(state)
    set_rng_state(state["rng"])  # last: loading must not shift the draws that follow

if args.kill_in_save_at_step is not None:
    real_replace = checkpoint.os.replace

    def replace_or_die(src, dst):
        # Power cut after the temporary file is complete, before it is renamed.
        if dst.endswith(f"{args.kill_in_save_at_step:08d}.pt"):
            os.kill(os.getpid(), signal.SIGKILL)
        real_replace(src, dst)

    checkpoint.os.replace = lambda src, dst: replace_or_die(str(src), str(dst))

while step < config["num_steps"]:
    step += 1
    replay_buffer.extend(new_transitions(8))  # online data: the writer wraps around at 256
    batch = replay_buffer.sample()
    noise_scale = random.uniform(0.0, 0.1) + float(np.random.uniform(0.0, 0.1))
    obs = batch["obs"] + noise_scale * torch.randn_like(batch["obs"])
    loss = (model(obs) - batch["target"]).pow(2).mean()
    optimizer.zero_grad()
    loss.backward()
    optimizer.step()
    scheduler.step()
    ema.update_parameters(model)
    losses.append(loss.item())
    log_sums.add({"loss": loss.detach()})
    if step % config["log_every"] == 0:
        logged.append([step, log_sums.means()["loss"], log_sums.count])
        log_sums.reset()
    if step % config["checkpoint_every"] == 0:
        manager.save(step, {
            **state_of(model=model, ema=ema, optimizer=optimizer, scheduler=scheduler,
                       replay_buffer=replay_buffer),
            "step": step, "losses": losses, "logged": logged, "config": config, "rng": get_rng_state(),
        })
    if step == args.kill_at_step:
        os.kill(os.getpid(), signal.SIGKILL)

save_checkpoint(args.out, {"model": model.state_dict(), "ema": ema.state_dict(), "losses": losses, "logged": logged})
