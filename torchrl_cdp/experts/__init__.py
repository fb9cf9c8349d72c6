"""Scripted experts and the datasets they write: robosuite demos in Robomimic HDF5, and the CLI.

Typical use::

    from torchrl_cdp.experts import ensure_robomimic_dataset
    path = ensure_robomimic_dataset("can", 200)        # generated on first use, then reused
    # or: python -m torchrl_cdp.experts.generate robomimic --task can --demos 200

Modules: :mod:`~torchrl_cdp.experts.robosuite_experts` (per-demo plans, the phase machine,
one episode), :mod:`~torchrl_cdp.experts.replay` (robosuite envs from ``env_args``,
observations from recorded states), :mod:`~torchrl_cdp.experts.writer` (Robomimic HDF5),
:mod:`~torchrl_cdp.experts.datasets` (file names, generation, reuse) and
:mod:`~torchrl_cdp.experts.generate` (the command line, PointMaze datasets included). The
PointMaze expert and its Minari datasets are in :mod:`torchrl_cdp.data.pointmaze`: they need
no robosuite env.

This package sits above :mod:`torchrl_cdp.data` and :mod:`torchrl_cdp.envs`, which import
nothing from it.
"""
from torchrl_cdp.experts.datasets import (
    DATASET_VERSION,
    GENERATION_ATTR,
    ensure_robomimic_dataset,
    generate_robomimic_dataset,
    robomimic_dataset_path,
    robomimic_datasets_root,
)
from torchrl_cdp.experts.replay import (
    check_offscreen_rendering,
    load_model_file,
    make_robosuite_env,
    observations_from_states,
    robomimic_observation,
)
from torchrl_cdp.experts.robosuite_experts import (
    APPROACH_MODES,
    CARRY_MODES,
    GRASP_YAWS,
    SCRIPTED_TASKS,
    SUCCESS_HOLD_STEPS,
    ExpertPlan,
    ScriptedExpert,
    collect_scripted_demo,
    sample_expert_plan,
)
from torchrl_cdp.experts.writer import VALID_FRACTION, RobomimicWriter, write_robomimic_hdf5

__all__ = [
    "APPROACH_MODES",
    "CARRY_MODES",
    "DATASET_VERSION",
    "GENERATION_ATTR",
    "GRASP_YAWS",
    "SCRIPTED_TASKS",
    "SUCCESS_HOLD_STEPS",
    "VALID_FRACTION",
    "ExpertPlan",
    "RobomimicWriter",
    "ScriptedExpert",
    "check_offscreen_rendering",
    "collect_scripted_demo",
    "ensure_robomimic_dataset",
    "generate_robomimic_dataset",
    "load_model_file",
    "make_robosuite_env",
    "observations_from_states",
    "robomimic_dataset_path",
    "robomimic_datasets_root",
    "robomimic_observation",
    "sample_expert_plan",
    "write_robomimic_hdf5",
]
