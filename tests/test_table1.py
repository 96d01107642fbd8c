"""experiments/table1.py on hand-made sweep directories with known answers: every sweep of
a task is judged on the episodes all of them ran, the best setting per algorithm is the
one with the best mean best-test-return, and the paper's metric follows."""

import csv
import json
import os

import pytest
from conftest import load_experiment


@pytest.fixture(scope="module")
def table1():
  return load_experiment("table1")


def _sweep(d, algo, curves, episodes, per_eval=None, speed=None):
  """A jaxnaf-sweep directory: curves {(setting, lr, noise): {seed: [returns]}}, tested
  every 500 env steps, after 5 episodes of 100 steps (or per_eval[seed] episodes, where
  episodes end early); speed: the program's recorded throughput fields, if any."""
  os.makedirs(d)
  json.dump({"command": f"jaxnaf-sweep --algo {algo}", "episodes": episodes,
             "programs": [{"program": 0, "config": {"algo": algo}, **(speed or {})}]},
            open(os.path.join(d, "sweep.json"), "w"))
  with open(os.path.join(d, "evals.csv"), "w", newline="") as f:
    w = csv.writer(f)
    w.writerow(["program", "member", "setting", "seed", "lr", "noise_scale", "episodes",
                "env_steps", "test_return"])
    m = 0
    for (setting, lr, noise), seeds in curves.items():
      for seed, ys in seeds.items():
        for k, y in enumerate(ys):
          n = (per_eval or {}).get(seed, 5)
          w.writerow([0, m, setting, seed, lr, noise, n * (k + 1), 500 * (k + 1), y])
        m += 1
  open(os.path.join(d, "results.csv"), "w").write("program\n")


def test_common_budget_best_setting_and_metric(tmp_path, table1):
  # NAF ran 4 evaluations (20 episodes), DDPG 6 (30): both are judged on 20.
  _sweep(tmp_path / "peg-naf", "naf", {
      (0, 1e-3, 0.1): {0: [-5, -2, -1, -1], 1: [-4, -3, -2, -1.02]},
      (1, 1e-4, 0.3): {0: [-9, -8, -7, -6], 1: [-9, -9, -8, -7]}}, 200)
  _sweep(tmp_path / "peg-ddpg", "ddpg", {
      (0, 1e-3, 0.3): {0: [-6, -5, -4, -3, 10, 10], 1: [-6, -5, -4, -3, 10, 10]},
      (1, 1e-4, 0.1): {0: [-4, -3, -2.5, -2.5, -2.5, -2.5],
                       1: [-4, -3, -3, -3, -3, -3]}}, 200,
         speed=dict(aggregate_env_steps_per_s=123.4, wall_s=600.0, members=4, devices=2,
                    stopped_at_time_limit=True))
  best, span = table1.load(table1.task_dirs(str(tmp_path), "peg"))
  assert span == (20, 20, 2000)
  n, d = best["naf"], best["ddpg"]
  assert (n["lr"], n["noise_scale"], n["seeds"]) == (1e-3, 0.1, 2)
  assert n["best_mean"] == pytest.approx(-1.01)  # bests -1 and -1.02
  assert n["eps_mean"] == pytest.approx(17.5)  # within 5% first at 15 and 20
  # DDPG's +10 comes after episode 20: on the common budget its best setting is lr 1e-4.
  assert (d["lr"], d["best_mean"]) == (1e-4, pytest.approx(-2.75))
  assert n["curve"][1].shape == (4, 2)
  assert table1.who_wins(d["best_mean"], n["best_mean"]) == "NAF"
  assert n["per_seed_best"] == [-1, -1.02] and n["per_seed_eps"] == [15, 20]
  assert d["per_seed_final"] == [-2.5, -3]  # the last tests within the common budget
  assert n["throughput"] is None and d["throughput"]["env_steps_per_s"] == 123.4
  gpu = {"programs": [{"program": 0, "aggregate_env_steps_per_s": 1.0, "devices": 1}],
         "versions": {"machine": "Intel(R) Xeon(R) Processor (amx), 16 cores; 1 x NVIDIA H200"}}
  assert table1.throughput(gpu, 0)["on"] == "1 x NVIDIA H200"
  # Two seeds of -1.01 +- 0.13 against -2.75 +- 3.2: the intervals overlap.
  assert table1.verdict(d, n) == "not resolved at 2 seeds (NAF ahead, CIs overlap)"
  # A budget over what every sweep ran is clipped to it.
  _, s30 = table1.load(table1.task_dirs(str(tmp_path), "peg"), budget=30)
  assert s30 == (20, 20, None)
  assert table1.main(["--out", str(tmp_path), "--random", str(tmp_path / "none.json"),
                      "--budget", "15"]) == 0
  text = open(tmp_path / "results.md").read()
  assert "| peg | 15 (paper: 690) |" in text and "jaxnaf-sweep --algo naf" in text
  assert "| peg, DDPG | -2.5, -3 | -2.5, -3 | -2.75 ± 3.2 | 15, 10 |" in text  # on 15 episodes
  assert "123 env-steps/s, 4 runs on 2 device(s), 10 min (stopped at its time limit)" in text
  assert os.path.exists(tmp_path / "curves.png") and os.path.exists(tmp_path / "curves_peg.png")


def test_runs_whose_episodes_end_early_share_env_steps(tmp_path, table1):
  """Walker-like: NAF's runs fall often (20 episodes per test), DDPG's stay up (2): both
  made 2,000 steps, so all four tests of each count, each on the run's own episodes."""
  _sweep(tmp_path / "walker2d-naf", "naf", {(0, 1e-3, 0.3): {0: [1, 5, 2, 2], 1: [1, 1, 4, 2]}},
         40, per_eval={0: 20, 1: 10})
  _sweep(tmp_path / "walker2d-ddpg", "ddpg", {(0, 1e-3, 0.3): {0: [1, 2, 3, 9], 1: [1, 2, 3, 7]}},
         40, per_eval={0: 2, 1: 2})
  best, span = table1.load(table1.task_dirs(str(tmp_path), "walker2d"))
  assert span == (8, 80, 2000)
  n, d = best["naf"], best["ddpg"]
  assert (n["best_mean"], n["eps_mean"]) == (pytest.approx(4.5), pytest.approx(35))  # 40, 30
  assert (d["best_mean"], d["eps_mean"]) == (pytest.approx(8), pytest.approx(8))
  assert n["curve"][0].tolist() == [15, 30, 45, 60]  # the seeds' mean episodes per test
  assert table1.main(["--out", str(tmp_path), "--random", str(tmp_path / "none.json")]) == 0
  assert "| walker2d | 8-80 (paper: 1530) |" in open(tmp_path / "results.md").read()
  # A run that fell often has more episodes than the paper's count, but one that stayed up
  # has fewer: the budget is still short of the paper's, and the label says so.
  _sweep(tmp_path / "long" / "walker2d-naf", "naf", {(0, 1e-3, 0.3): {0: [1, 2]}}, 40,
         per_eval={0: 1000})
  _sweep(tmp_path / "long" / "walker2d-ddpg", "ddpg", {(0, 1e-3, 0.3): {0: [1, 2]}}, 40,
         per_eval={0: 100})
  assert table1.main(["--out", str(tmp_path / "long"), "--random", "none.json"]) == 0
  assert "| walker2d | 200-2000 (paper: 1530) |" in open(tmp_path / "long" / "results.md").read()


def test_include_fills_the_tasks_out_lacks(tmp_path, table1, capsys):
  """A task under --out is read from there even where an --include has it too; a task only
  under an --include comes from it, and the notes and the table's command say so."""
  curves = {(0, 1e-3, 0.3): {0: [-3, -2], 1: [-3, -1]}}
  for d, task in (("out", "peg"), ("short", "peg"), ("short", "reacher3")):
    for algo in ("naf", "ddpg"):
      _sweep(tmp_path / d / f"{task}-{algo}", algo,
             {k: {s: [y + (d == "short") * 100 for y in ys] for s, ys in v.items()}
              for k, v in curves.items()}, 10)
  out, short = str(tmp_path / "out"), str(tmp_path / "short")
  assert table1.main(["--out", out, "--include", short, "--random", "none.json"]) == 0
  text = open(tmp_path / "out" / "results.md").read()
  assert "| peg | 10 (paper: 690) | - | -1.5 ± 6.4 |" in text  # from --out, not +100
  assert "| reacher3 | 10 (paper: 1370) | - | 98.5 ± 6.4 |" in text
  assert f"Rows not run into `{out}`: reacher3 from `{short}`." in text
  assert f"`python experiments/table1.py --out {out} --include {short}`" in text
  with pytest.raises(SystemExit):
    table1.main(["--out", out, "--include", str(tmp_path / "nope")])
  assert "--include: no such directory" in capsys.readouterr().err


def test_verdict_names_a_winner_only_outside_the_intervals(table1):
  r = lambda m, h, n=5: dict(best_mean=m, best_ci95=h, seeds=n)  # noqa: E731
  assert table1.verdict(r(-3.0, 0.5), r(-1.0, 0.5)) == "NAF"
  assert table1.verdict(r(-3.0, 1.5), r(-1.0, 0.6)) == (
      "not resolved at 5 seeds (NAF ahead, CIs overlap)")
  assert table1.verdict(r(-1.0, 5.0), r(-1.02, 5.0)) == "tie (within 5%)"
  assert table1.verdict(r(2.0, float("nan"), 1), r(1.0, float("nan"), 1)) == (
      "DDPG (1 seed: no interval)")


def test_who_wins_tie_rule(table1):
  assert table1.who_wins(-1.0, -1.04) == "tie (within 5%)"
  assert table1.who_wins(-1.0, -1.2) == "DDPG"
  assert table1.who_wins(8.23, 7.91) == "tie (within 5%)"


def test_paper_budget_script(tmp_path):
  """experiments/table1_paper.sh: every command it would run parses as a jaxnaf-sweep, runs
  the paper's episodes for its task, and for a committed sweep matches its recorded
  setting; a run directory that exists is resumed, and an unknown task is refused."""
  import subprocess
  from pathlib import Path

  from jaxnaf.cli import sweep as sweep_cli

  root = Path(__file__).resolve().parents[1]
  paper_episodes = {"cartpole_swingup": 420, "reacher3": 1370, "peg": 690, "swimmer6": 220,
                    "canada2d": 1040, "gripper_mobile": 1350, "gripper": 2420}

  def dry(**env):
    r = subprocess.run(["bash", "experiments/table1_paper.sh"], cwd=root, text=True,
                       capture_output=True, env={**os.environ, "DRY": "1", **env})
    return r.returncode, r.stdout, r.stderr

  rc, out, _ = dry(OUT=str(tmp_path), LIMIT="600")
  runs = [line.split() for line in out.splitlines() if "jaxnaf-sweep" in line]
  assert rc == 0 and len(runs) == 2 * len(paper_episodes) + 1  # + swimmer6's NAF at 1e-3
  parser = sweep_cli.build_parser()
  seen = set()
  for words in runs:
    args = parser.parse_args(words[words.index("jaxnaf-sweep") + 1:])
    seen.add((args.env, args.algo))
    name = os.path.basename(args.run_dir)
    assert int(args.episodes) == paper_episodes[args.env] and args.seeds == "5"
    assert args.time_limit == 600 and args.run_dir == f"{tmp_path}/{name}"
    assert name in (f"{args.env}-{args.algo}", f"{args.env}-{args.algo}-lr{args.lr}")
    committed = root / "experiments/results/table1_paper" / name
    if (committed / "sweep.json").exists():
      saved = json.load(open(committed / "sweep.json"))
      assert saved["episodes"] == int(args.episodes)
      assert [s["lr"] for s in saved["settings"]] == [float(args.lr)]
  assert seen == {(t, a) for t in paper_episodes for a in ("naf", "ddpg")}

  os.makedirs(tmp_path / "peg-naf")
  open(tmp_path / "peg-naf" / "sweep.json", "w").write("{}")
  rc, out, _ = dry(OUT=str(tmp_path), TASKS="peg")
  assert rc == 0 and f"--resume {tmp_path}/peg-naf --quiet" in out
  assert f"--run-dir {tmp_path}/peg-ddpg" in out
  rc, _, err = dry(OUT=str(tmp_path), TASKS="peg walker9")
  assert rc == 2 and err.strip().startswith("table1_paper.sh: unknown task walker9")
