"""examples/paper_tables.py on fake run folders (Hydra config + CSVLogger scalars, the layout of a real run):
cells equal to hand-computed mean ± std over seeds, the paper's column order, labels of runs made before the
`algo` switch, the error (or split) on runs that differ in other settings, the bold best, the average and time
rows, the data rows, --last, the plot; real run folders under multirun/ when they exist; and the --dry-run
commands of examples/run_grid.py (the results and baselines grids of both examples, with the right overrides,
composing against the examples' `algo` config group)."""
import importlib.util
import os
import shlex
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from omegaconf import OmegaConf

ROOT = Path(__file__).resolve().parents[1]
SCRIPT = ROOT / "examples" / "paper_tables.py"

spec = importlib.util.spec_from_file_location("paper_tables", SCRIPT)
paper_tables = importlib.util.module_from_spec(spec)
sys.modules[spec.name] = paper_tables  # its dataclasses look their module up
spec.loader.exec_module(paper_tables)

OFFLINE = ["BC", "IQL", "DQL", "EDP", "IDQL", "CDP"]
IMITATION = ["BC-GMM", "DP-DiT", "DP-Unet", "DBC-DiT", "CDP-DiT", "CDP-Unet", "DBC", "CDP"]


def write_run(folder: Path, config: dict, metrics: dict) -> Path:
    """A run folder as the examples write it: .hydra/config.yaml and logs/<exp>/scalars/<metric>.csv."""
    (folder / ".hydra").mkdir(parents=True)
    OmegaConf.save(OmegaConf.create(config), folder / ".hydra" / "config.yaml")
    for name, rows in metrics.items():
        path = folder / "logs" / "exp_seed" / "scalars" / f"{name}.csv"
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text("".join(f"{step},{value}\n" for step, value in rows))
    return folder


def offline_config(algo, seed, *, coef=0.0, dataset="pointmaze/umaze", fraction=1.0, noise=0.0, steps=100):
    config = {"dataset": dataset, "seed": seed, "resume": False,
              "replay_buffer": {"batch_size": 256, "data_fraction": fraction, "action_noise": noise},
              "optim": {"gradient_steps": steps, "actor_lr": 1e-3},
              "network": {"hidden_dim": 128, "num_threads": 1},
              "loss": {"contraction_coef": coef, "eta": 0.1},
              "logger": {"eval_episodes": 10, "eval_iter": steps}}
    if algo is not None:  # runs made after the algo switch: the group's name and the baselines' sections
        config["algo"] = {"name": algo}
        config["iql"] = {"expectile": 0.7}
    return config


def imitation_config(algo, seed, *, coef=0.0, denoiser="residual_mlp", dataset="scripted/lift"):
    config = {"dataset": dataset, "obs": "lowdim", "seed": seed,
              "replay_buffer": {"horizon": 8, "data_fraction": 1.0, "action_noise": 0.0},
              "optim": {"gradient_steps": 100}, "network": {"denoiser": denoiser},
              "loss": {"contraction_coef": coef}, "logger": {"eval_episodes": 20}}
    if algo is not None:
        config["algo"] = {"name": algo}
    return config


def metrics(score, *, sensitivity=0.5, rates=(20.0, 40.0), score_name="eval/normalized_score", steps=100):
    return {score_name: [(steps // 2, -1.0), (steps, score)],
            "eval/sampler_sensitivity": [(steps // 2, 9.0), (steps, sensitivity)],
            "train/steps_per_s": [(steps // 2, rates[0]), (steps, rates[1])]}


def tables(text: str) -> list[list[list[str]]]:
    """The Markdown tables of the output: rows of stripped cells, header first, the |---| line dropped."""
    out, current = [], None
    for line in text.splitlines():
        if line.startswith("|"):
            if current is None:
                current = []
                out.append(current)
            if not line.startswith("|---"):
                current.append([cell.strip() for cell in line.strip("|").split("|")])
        else:
            current = None
    return out


def cell(values, decimals, bold=False):
    text = f"{np.mean(values):.{decimals}f} ± {np.std(values):.{decimals}f} ({len(values)})"
    return f"**{text}**" if bold else text


def run_main(args, capsys):
    code = paper_tables.main([str(a) for a in args])
    captured = capsys.readouterr()
    return code, captured.out, captured.err


@pytest.fixture()
def offline_runs(tmp_path):
    """Every Table 1 algo on two mazes, 3 seeds; EDP and CDP made the old way (no `algo` in the config)."""
    rng = np.random.default_rng(0)
    expected = {}
    new, old = tmp_path / "baselines", tmp_path / "results_full"
    for dataset in ("pointmaze/umaze", "pointmaze/medium"):
        for algo, base in (("bc", 10.0), ("iql", 20.0), ("dql", 30.0), ("edp", 40.0), ("idql", 50.0), ("cdp", 60.0)):
            for seed in range(3):
                score = base + (5.0 if dataset.endswith("medium") else 0.0) + float(rng.uniform(-4, 4))
                sens = 0.4 - 0.01 * base / 10 + float(rng.uniform(-0.02, 0.02))
                rates = (float(rng.uniform(10, 30)), float(rng.uniform(10, 30)))
                if algo in ("edp", "cdp"):
                    config = offline_config(None, seed, coef=0.1 if algo == "cdp" else 0, dataset=dataset)
                    folder = old / f"{dataset.split('/')[1]}_{algo}_{seed}"
                else:
                    config = offline_config(algo, seed, dataset=dataset)
                    folder = new / algo / f"{dataset.split('/')[1]}_{seed}"
                write_run(folder, config, metrics(score, sensitivity=sens, rates=rates))
                expected.setdefault((dataset, algo), []).append((score, sens, rates))
    return new, old, expected


def test_offline_table_cells_order_bold_average_and_time(offline_runs, tmp_path, capsys):
    new, old, expected = offline_runs
    out = tmp_path / "table.md"
    code, text, err = run_main(["offline", new, old, "--out", out], capsys)
    assert code == 0, err
    assert out.read_text() == text
    score, sensitivity = tables(text)
    assert score[0] == ["dataset", *OFFLINE]  # the paper's order; no "data" column: full data everywhere
    rows = {row[0]: row for row in score}
    algos = ["bc", "iql", "dql", "edp", "idql", "cdp"]
    for dataset in ("pointmaze/umaze", "pointmaze/medium"):
        means = [np.mean([s for s, _, _ in expected[(dataset, a)]]) for a in algos]
        best = int(np.argmax(np.round(means, 1)))
        assert rows[dataset][1:] == [cell([s for s, _, _ in expected[(dataset, a)]], 1, bold=i == best)
                                     for i, a in enumerate(algos)]
    # average: mean over rows of the cell means ± mean of the cell stds (the paper's); CDP is best here
    for i, algo in enumerate(algos):
        per_row = [[s for s, _, _ in expected[(d, algo)]] for d in ("pointmaze/medium", "pointmaze/umaze")]
        text_cell = f"{np.mean([np.mean(v) for v in per_row]):.1f} ± {np.mean([np.std(v) for v in per_row]):.1f}"
        assert rows["**average**"][1 + i] == (f"**{text_cell}**" if algo == "cdp" else text_cell)
    # time: 1e5 / throughput, averaged over each run's log intervals, mean ± std over the column's 6 runs
    for i, algo in enumerate(algos):
        times = [1e5 * np.mean([1 / r for r in rates]) for d in ("pointmaze/umaze", "pointmaze/medium")
                 for _, _, rates in expected[(d, algo)]]
        assert rows["time (s / 100k steps)"][1 + i] == cell(times, 0)
    # sensitivity: "-" for the policies without a sampler even though a value was logged; lowest in bold
    assert sensitivity[0] == ["dataset", *OFFLINE]
    umaze = next(row for row in sensitivity if row[0] == "pointmaze/umaze")
    assert umaze[1:3] == ["-", "-"]
    sens = {a: [v for _, v, _ in expected[("pointmaze/umaze", a)]] for a in ("dql", "edp", "idql", "cdp")}
    lowest = min(sens, key=lambda a: round(float(np.mean(sens[a])), 3))
    assert umaze[3:] == [cell(sens[a], 3, bold=a == lowest) for a in ("dql", "edp", "idql", "cdp")]
    assert "population std" in text and "last evaluation (10 episodes), after 100 gradient steps" in text
    assert "γ: CDP 0.1." in text


def test_metric_choice_and_missing_columns_left_out(offline_runs, capsys):
    new, _, _ = offline_runs
    code, text, err = run_main(["offline", new, "--metric", "sensitivity"], capsys)
    assert code == 0, err
    (only,) = tables(text)
    assert only[0] == ["dataset", "BC", "IQL", "DQL", "IDQL"]  # no EDP / CDP runs in this folder
    assert "Normalized score" not in text and "Sampler sensitivity" in text


def test_old_and_new_runs_of_one_algo_share_a_cell(tmp_path, capsys):
    # an old CDP run lacks the keys added with the algo switch (algo, iql.*): they are not compared
    write_run(tmp_path / "old0", offline_config(None, 0, coef=0.1), metrics(30.0))
    write_run(tmp_path / "old1", offline_config(None, 1, coef=0.1), metrics(34.0))
    write_run(tmp_path / "new2", offline_config("cdp", 2, coef=0.1), metrics(38.0))
    code, text, err = run_main(["offline", tmp_path, "--metric", "score"], capsys)
    assert code == 0, err
    (table,) = tables(text)
    assert table[0] == ["dataset", "CDP"] and table[1] == ["pointmaze/umaze", cell([30.0, 34.0, 38.0], 1)]


def test_imitation_column_order_old_labels_and_gamma_per_task(tmp_path, capsys):
    specs = [  # (algo in the config or None, coef, denoiser, column)
        (None, 0.0, "residual_mlp", "DBC"), (None, 0.01, "residual_mlp", "CDP"), (None, 0.0, "dit", "DBC-DiT"),
        (None, 0.01, "dit", "CDP-DiT"), ("cdp_unet", 0.01, "unet", "CDP-Unet"),
        ("bc_gmm", 0.0, "residual_mlp", "BC-GMM"),
        ("dp_unet", 0.0, "unet", "DP-Unet"),
    ]
    expected = {}
    for task, gamma_scale in (("scripted/lift", 1.0), ("scripted/can", 10.0)):
        for k, (algo, coef, denoiser, column) in enumerate(specs):
            for seed in range(2):
                success = round(0.1 * k + 0.05 * seed + (0.0 if task.endswith("lift") else 0.02), 4)
                config = imitation_config(algo, seed, coef=coef * gamma_scale, denoiser=denoiser, dataset=task)
                write_run(tmp_path / task.split("/")[1] / f"{column}_{seed}", config,
                          metrics(success, score_name="eval/success_rate"))
                expected.setdefault((task, column), []).append(success)
    code, text, err = run_main(["imitation", tmp_path], capsys)
    assert code == 0, err
    score, sensitivity = tables(text)
    columns = [c for c in IMITATION if c != "DP-DiT"]  # no DP-DiT runs: left out
    assert score[0] == ["dataset", *columns]
    lift = next(row for row in score if row[0] == "scripted/lift")
    assert [c.strip("*") for c in lift[1:]] == [cell(expected[("scripted/lift", c)], 2) for c in columns]
    assert lift[1 + columns.index("DP-Unet")].startswith("**")  # the highest success rate of the row
    assert sum(c.startswith("**") for c in lift) == 1
    assert next(row for row in sensitivity if row[0] == "scripted/lift")[1] == "-"  # BC-GMM: no sampler
    # gamma differs between the tasks only: one column each, gamma per row in the caption
    assert "CDP 0.01 (scripted/lift), 0.1 (scripted/can)" in text
    assert "CDP-DiT 0.01 (scripted/lift), 0.1 (scripted/can)" in text


def test_runs_that_declare_their_algo_are_labelled_by_it_not_by_gamma(tmp_path, capsys):
    def declared(name, seed, *, coef, title, order, actor="diffusion"):
        config = offline_config(None, seed)
        del config["loss"]["contraction_coef"]  # today's configs: the contraction group
        config["contraction"] = {"coef": coef, "type": "step_map"}
        config["algo"] = {"name": name, "family": "offline", "title": title, "order": order, "loss": "edp",
                          "actor": actor, "uses_contraction": name == "cdp", "baseline": None}
        return config

    for seed in range(2):
        # algo=cdp with gamma 0 stays CDP; a row no algo file knows takes its title and actor from its config
        write_run(tmp_path / f"cdp{seed}", declared("cdp", seed, coef=0.0, title="CDP", order=6), metrics(50.0))
        write_run(tmp_path / f"new{seed}", declared("fql", seed, coef=0.0, title="FQL", order=7, actor="gaussian"),
                  metrics(70.0))
    code, text, err = run_main(["offline", tmp_path], capsys)
    assert code == 0, err
    score, sensitivity = tables(text)
    assert score[0][1:] == ["CDP", "FQL"] and sensitivity[0][1:] == ["CDP", "FQL"]
    assert sensitivity[1][2] == "-" and sensitivity[1][1].strip("*") == cell([0.5, 0.5], 3)


def test_runs_differing_in_another_setting_are_an_error_or_split(tmp_path, capsys):
    write_run(tmp_path / "a", offline_config("cdp", 0, coef=0.1, steps=100), metrics(30.0, steps=100))
    write_run(tmp_path / "b", offline_config("cdp", 1, coef=0.1, steps=200), metrics(40.0, steps=200))
    code, _, err = run_main(["offline", tmp_path], capsys)
    assert code == 2
    assert "CDP on pointmaze/umaze: its 2 runs differ in" in err
    assert "optim.gradient_steps: 100, 200" in err and "logger.eval_iter" not in err  # logger keys never count
    code, text, err = run_main(["offline", tmp_path, "--split", "optim.gradient_steps", "--metric", "score"], capsys)
    assert code == 0, err
    (table,) = tables(text)
    assert table[0] == ["dataset", "CDP (gradient_steps=100)", "CDP (gradient_steps=200)"]
    assert table[1][1:] == [cell([30.0], 1), "**" + cell([40.0], 1) + "**"]
    assert "after CDP (gradient_steps=100) 100, CDP (gradient_steps=200) 200 gradient steps" in text


def test_gamma_sweep_within_a_row_splits_the_column(tmp_path, capsys):
    for coef, base in ((0.1, 30.0), (1.0, 20.0)):
        for seed in range(2):
            write_run(tmp_path / f"{coef}_{seed}", offline_config("cdp", seed, coef=coef), metrics(base + seed))
    write_run(tmp_path / "edp", offline_config("edp", 0), metrics(25.0))
    code, text, err = run_main(["offline", tmp_path, "--metric", "score"], capsys)
    assert code == 0, err
    (table,) = tables(text)
    assert table[0] == ["dataset", "EDP", "CDP (γ=0.1)", "CDP (γ=1)"]
    assert table[1][1:] == [cell([25.0], 1), "**" + cell([30.0, 31.0], 1) + "**", cell([20.0, 21.0], 1)]


def test_a_seed_twice_in_one_cell_is_an_error(tmp_path, capsys):
    write_run(tmp_path / "sweep1" / "0", offline_config(None, 0, coef=0.1), metrics(30.0))
    write_run(tmp_path / "sweep2" / "0", offline_config(None, 0, coef=0.1), metrics(31.0))
    code, _, err = run_main(["offline", tmp_path / "sweep1", tmp_path / "sweep2"], capsys)
    assert code == 2 and "CDP on pointmaze/umaze: two runs with seed 0" in err
    code, _, err = run_main(["offline", tmp_path / "sweep1", tmp_path / "sweep1"], capsys)  # one folder twice: once
    assert code == 0, err


def test_data_settings_make_rows_and_last_k(tmp_path, capsys):
    for name, fraction, noise in (("full", 1.0, 0.0), ("data10", 0.1, 0.0), ("noisy", 1.0, 0.1)):
        for seed in range(2):
            write_run(tmp_path / name / str(seed), offline_config("iql", seed, fraction=fraction, noise=noise),
                      {"eval/normalized_score": [(50, 10.0 * seed), (100, 20.0 + seed)]})
    code, text, err = run_main(["offline", tmp_path, "--metric", "score", "--last", "2"], capsys)
    assert code == 0, err
    (table,) = tables(text)
    assert table[0] == ["dataset", "data", "IQL"]
    assert [row[:2] for row in table[1:4]] == [["pointmaze/umaze", "full"], ["pointmaze/umaze", "10%"],
                                               ["pointmaze/umaze", "noise 0.1"]]
    assert table[1][2] == cell([10.0, 15.5], 1)  # seed 0: mean(0, 20); seed 1: mean(10, 21)
    assert "mean of its last 2 evaluations" in text
    assert not any(row[0].startswith("time") for row in table)  # no throughput logged


def test_wrong_mode_and_missing_scores_are_reported(tmp_path, capsys):
    write_run(tmp_path / "il", imitation_config("dbc", 0), metrics(0.5, score_name="eval/success_rate"))
    code, _, err = run_main(["offline", tmp_path], capsys)
    assert code == 2 and "looks like a run of examples/imitation/dbc_cdp.py" in err
    write_run(tmp_path / "rl" / "crashed", offline_config("bc", 0), {"train/steps_per_s": [(10, 5.0)]})
    write_run(tmp_path / "rl" / "ok", offline_config("bc", 1), metrics(12.0))
    code, text, err = run_main(["offline", tmp_path / "rl", "--metric", "score"], capsys)
    assert code == 0 and "1 run(s) without a logged normalized score left out" in err
    assert tables(text)[0][1][1] == cell([12.0], 1)


def test_a_run_whose_final_evaluation_is_missing_is_reported(tmp_path, capsys):
    done = metrics(12.0)
    evaluating = {**metrics(14.0), "eval/normalized_score": [(50, 14.0)]}  # trained to 100, evaluated at 50 only
    write_run(tmp_path / "done", offline_config("bc", 0), done)
    write_run(tmp_path / "evaluating", offline_config("bc", 1), evaluating)
    code, text, err = run_main(["offline", tmp_path, "--metric", "score"], capsys)
    assert code == 0 and "evaluating: its last normalized score is from step 50 of 100" in err
    assert "done:" not in err
    assert tables(text)[0][1][1] == cell([12.0, 14.0], 1)


def test_docstring_examples():
    import doctest

    assert doctest.testmod(paper_tables, optionflags=doctest.NORMALIZE_WHITESPACE).failed == 0


def test_plot_writes_a_png(offline_runs, tmp_path, capsys):
    new, old, _ = offline_runs
    figure = tmp_path / "bars.png"
    code, text, err = run_main(["offline", new, old, "--plot", figure], capsys)
    assert code == 0, err
    assert figure.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and f"wrote {figure}" in text


@pytest.mark.parametrize("mode, folder, columns", [
    ("offline", "results_pointmaze/full", ["EDP", "CDP"]), ("imitation", "results_can/full", ["DBC", "CDP"])])
def test_real_run_folders_give_a_table(mode, folder, columns, capsys):
    root = ROOT / "multirun" / folder
    if not root.is_dir():
        pytest.skip(f"no {root} here (made by examples/run_grid.py {mode} results)")
    code, text, err = run_main([mode, root, "--metric", "score"], capsys)
    assert code == 0, err
    (table,) = tables(text)
    assert table[0][0] == "dataset" and table[0][-2:] == columns
    # the CDP cell of the first row: the runs' final evaluations, as their summary.json records them
    import json

    dataset = table[1][0]
    name = "eval/normalized_score" if mode == "offline" else "eval/success_rate"
    finals = [json.loads(p.read_text()) for p in root.rglob("summary.json")]  # full/N or full/<group>/N
    values = [s["final"][name] for s in finals if s["dataset"] == dataset and s["contraction_coef"] > 0]
    assert values and table[1][-1].strip("*") == cell(values, 1 if mode == "offline" else 2)


# --- the results / baselines driver (--dry-run) ---

def dry_run(family, grid, out, *args):
    proc = subprocess.run([sys.executable, str(ROOT / "examples" / "run_grid.py"), family, grid, str(out), *args,
                           "--dry-run", "--python", "python"], capture_output=True, text=True, timeout=60, cwd=ROOT)
    return proc, [shlex.split(line) for line in proc.stdout.splitlines()]


def overrides(command):
    return dict(arg.split("=", 1) for arg in command if "=" in arg)


def composed(example: str, command: list[str]):
    """The config the command's first job would run with (sweeps: their first value)."""
    from hydra import compose, initialize_config_dir

    folder = ROOT / "examples" / example
    args = [a.split(",")[0] if "," in a else a for a in command[2:]
            if "=" in a and not a.startswith(("hydra.", "hydra/"))]
    with initialize_config_dir(str(folder), version_base="1.3"):
        return compose("config", overrides=args)


def test_offline_grids_dry_run(tmp_path):
    out = tmp_path / "out"
    proc, commands = dry_run("offline", "baselines", out)
    assert proc.returncode == 0, proc.stderr
    (train, table) = commands  # one multirun of every row of Table 1
    algos = ["bc", "iql", "dql", "edp", "idql", "cdp"]
    args = overrides(train)
    assert train[:3] == ["python", "examples/offline_rl/edp_cdp.py", "-m"] and args["algo"] == ",".join(algos)
    assert args["hydra/launcher"] == "joblib" and args["hydra.sweep.dir"] == f"{out}/full"
    assert args["dataset"] == "pointmaze/umaze,pointmaze/medium" and args["seed"] == "0,1,2"
    assert (args["replay_buffer.data_fraction"], args["replay_buffer.action_noise"]) == ("1.0", "0.0")
    assert args["logger.eval_iter"] == "3000"  # the results grid's evaluation, so its EDP / CDP runs fit in
    assert "contraction.coef" not in args  # each algo file sets its gamma
    for algo in algos:
        cfg = composed("offline_rl", [a if not a.startswith("algo=") else f"algo={algo}" for a in train])
        assert cfg.algo.name == algo and cfg.optim.gradient_steps == 3000
        assert (float(cfg.contraction.coef) > 0) == (algo == "cdp")
    assert table[:3] == ["python", "examples/paper_tables.py", "offline"]
    assert table[3:] == [str(out), "--out", f"{out}/paper_table.md", "--plot", f"{out}/paper_table.png"]
    proc, commands = dry_run("offline", "baselines", out, "--algos", "bc,iql,dql,idql", "--extra-dirs",
                             "multirun/results_pointmaze/full")
    assert overrides(commands[0])["algo"] == "bc,iql,dql,idql"
    assert commands[-1][3:5] == [str(out), "multirun/results_pointmaze/full"]
    proc, commands = dry_run("offline", "baselines", out, "--algos", "bc,td3")
    assert proc.returncode == 2 and commands == [] and "unknown algo 'td3'" in proc.stderr
    # the results grid: EDP against CDP per data setting, then the mean +- std table
    proc, commands = dry_run("offline", "results", out, "network.hidden_dim=64")
    assert proc.returncode == 0, proc.stderr
    *train, table = commands
    assert [overrides(c)["hydra.sweep.dir"] for c in train] == [f"{out}/{s}" for s in ("full", "data10", "noisy")]
    assert [(overrides(c)["replay_buffer.data_fraction"], overrides(c)["replay_buffer.action_noise"]) for c in train] \
        == [("1.0", "0.0"), ("0.1", "0.0"), ("1.0", "0.1")]
    assert all(overrides(c)["algo"] == "edp,cdp" and c[-1] == "network.hidden_dim=64" for c in train)
    assert table == ["python", "examples/offline_rl/aggregate.py", str(out), "--plot", f"{out}/results.png",
                     "--curves", f"{out}/curves.png"]


def test_imitation_grids_dry_run(tmp_path):
    out = tmp_path / "out"
    proc, commands = dry_run("imitation", "baselines", out)
    assert proc.returncode == 0, proc.stderr
    *train, table = commands
    plain, contractive = ["bc_gmm", "dp_dit", "dp_unet", "dbc_dit"], ["cdp_dit", "cdp_unet"]
    gamma = {"lift": "0.01", "can": "0.1"}  # the paper's Table 5, low-dim
    # per task one multirun of the rows without contraction, then one per gamma of the cdp rows: the task's, and
    # CDP-DiT's own 0.01 where it differs (PickPlaceCan)
    assert [(overrides(c)["dataset"], overrides(c)["algo"], overrides(c).get("contraction.coef")) for c in train] == [
        ("scripted/lift", ",".join(plain), None), ("scripted/lift", ",".join(contractive), "0.01"),
        ("scripted/can", ",".join(plain), None), ("scripted/can", "cdp_unet", "0.1"), ("scripted/can", "cdp_dit", "0.01")]
    for command in train:
        args = overrides(command)
        task, members = args["dataset"].split("/")[1], args["algo"].split(",")
        group = "contractive" if members[0].startswith("cdp") else "baselines"
        if task == "can" and members == ["cdp_dit"]:
            group = "contractive_gamma0.01"
        expected = {"baselines": None, "contractive": gamma[task], "contractive_gamma0.01": "0.01"}[group]
        assert command[:3] == ["python", "examples/imitation/dbc_cdp.py", "-m"]
        assert args["hydra.sweep.dir"] == f"{out}/{task}/full/{group}" and args["seed"] == "0,1,2"
        assert (args["logger.eval_iter"], args["logger.eval_episodes"]) == ("2500", "20")
        assert args.get("contraction.coef") == expected
        for algo in members:
            cfg = composed("imitation", [a if not a.startswith("algo=") else f"algo={algo}" for a in command])
            assert cfg.algo.name == algo
            assert float(cfg.contraction.coef) == (0.0 if expected is None else float(expected))
    # --gamma overrides CDP-DiT's own gamma too: one contractive multirun per task again
    _, commands = dry_run("imitation", "baselines", out, "--tasks", "can", "--gamma", "0.1")
    assert [(overrides(c)["algo"], overrides(c).get("contraction.coef")) for c in commands[:-1]] == [
        (",".join(plain), None), (",".join(contractive), "0.1")]
    assert table[:4] == ["python", "examples/paper_tables.py", "imitation", str(out)]
    proc, commands = dry_run("imitation", "baselines", out, "--algos", "cdp,dbc", "--tasks", "can", "--gamma", "1.0")
    assert [(overrides(c)["algo"], overrides(c).get("contraction.coef")) for c in commands[:-1]] == [
        ("dbc", None), ("cdp", "1")]
    proc, _ = dry_run("imitation", "baselines", out, "--tasks", "transport")
    assert proc.returncode == 2 and "unknown task 'transport'" in proc.stderr
    # the results grid: DBC against CDP per data setting on Lift, then the mean +- std table
    proc, commands = dry_run("imitation", "results", out)
    *train, table = commands
    assert [(overrides(c)["hydra.sweep.dir"], overrides(c)["algo"]) for c in train] == [
        (f"{out}/{s}/{g}", a) for s in ("full", "data10", "noisy") for g, a in (("baselines", "dbc"),
                                                                                 ("contractive", "cdp"))]
    assert table[1] == "examples/offline_rl/aggregate.py"
