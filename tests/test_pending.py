"""experiments/pending.py: the paper-budget runs as resumable jaxnaf-sweep slices."""

import json
import os
import shlex

import pytest

from conftest import load_experiment
from jaxnaf.cli import sweep as sweep_cli

pending = load_experiment("pending")


@pytest.mark.parametrize("run", pending.PLAN, ids=lambda r: f"{r.group}/{r.name}")
def test_every_planned_run_is_a_valid_sweep(run, tmp_path):
  """Each run's command parses and validates as jaxnaf-sweep would start it (a typo in a
  flag would otherwise surface hours into a slice)."""
  argv = [*run.argv, *pending.RUN_OPTS, "--run-dir", str(tmp_path / "r")]
  pl = sweep_cli.plan(sweep_cli.build_parser().parse_args(argv))
  assert pl.episodes == run.episodes
  assert len(pl.seeds) == 5 and len(pl.configs) == 1


def test_plan_names_are_unique():
  names = [f"{r.group}/{r.name}" for r in pending.PLAN]
  assert len(names) == len(set(names))


def _fake_run(root, run, status, episodes_done, ckpt_steps=()):
  d = root / run.group / run.name
  d.mkdir(parents=True)
  progs = [{"episodes_done": episodes_done, "wall_s": 10.0, "compile_s": 1.0}]
  (d / "sweep.json").write_text(json.dumps({"status": status, "programs": progs}))
  for s in ckpt_steps:
    (d / "program-0" / "checkpoints" / str(s)).mkdir(parents=True)
  return d


def test_status_from_records_checkpoints_and_ledger(tmp_path, monkeypatch):
  monkeypatch.setenv("JAXNAF_RUNS", str(tmp_path))
  monkeypatch.setattr(pending, "RESULTS", str(tmp_path / "results"))  # nothing committed
  a, b, c = pending.PLAN[0], pending.PLAN[1], pending.PLAN[-1]
  _fake_run(tmp_path, a, "complete", a.episodes)
  # a slice killed after its checkpoint at 30 but before its record (20): the checkpoint counts
  _fake_run(tmp_path, b, "running", 20.0, ckpt_steps=(10, 30))
  assert pending.state(a) == "complete" and pending.episodes_done(a) == a.episodes
  assert pending.state(b) == "partial" and pending.episodes_done(b) == 30
  assert pending.state(c) == "not started" and pending.episodes_done(c) == 0
  assert pending.rate(c) == (c.estimate, "estimate")
  # two slices of b: 30 episodes in 1,800 s -> 60 an hour, measured
  with open(tmp_path / "slices.jsonl", "w") as f:
    for before, after in ((0, 10), (10, 30)):
      f.write(json.dumps({"run": f"{b.group}/{b.name}", "wall_s": 900.0,
                          "episodes_before": before, "episodes_after": after}) + "\n")
  per_h, src = pending.rate(b)
  assert per_h == pytest.approx(60.0) and src.startswith("measured")
  rows = {r[0]: r for r in pending.status()}
  assert rows[f"{b.group}/{b.name}"][4] == f"{(b.episodes - 30) / 60.0:.1f}"
  assert rows[f"{a.group}/{a.name}"][4] == "0.0"


def test_commands_start_then_resume(tmp_path, monkeypatch):
  monkeypatch.setenv("JAXNAF_RUNS", str(tmp_path))
  monkeypatch.setattr(pending, "RESULTS", str(tmp_path / "results"))
  run = pending.PLAN[-1]
  start = pending.command(run, 600, core=None)
  assert start[-2:] == ["--run-dir", str(tmp_path / run.group / run.name)]
  assert "--time-limit" in start and start[start.index("--time-limit") + 1] == "600"
  assert start[start.index("--devices") + 1] == "1"
  two = pending.command(run, 600, core="0,1", devices=2)
  assert two[two.index("--devices") + 1] == "2" and start.count("--devices") == 1
  assert two[two.index("--threads") + 1] == "flags1"  # '1' would pin both to one core
  if two[0] == "taskset":
    assert two[:3] == ["taskset", "-c", "0,1"]
  _fake_run(tmp_path, run, "running", 5.0)
  resume = pending.command(run, 900, core=None, devices=2)
  assert "--devices" not in resume  # a resume keeps the devices the run started with
  assert resume[resume.index("--resume") + 1] == str(tmp_path / run.group / run.name)
  assert os.path.basename(resume[0]).startswith("python") or "python" in resume[0]


def test_only_unknown_name_is_one_line(capsys):
  with pytest.raises(SystemExit) as e:
    pending.main(["status", "--only", "nope"])
  assert e.value.code == 2
  assert "--only: no run named 'nope'" in capsys.readouterr().err


def test_collect_builds_the_imagination_table(tmp_path, monkeypatch):
  """Two complete Figure 2c variants: their outputs copied (no checkpoints) and
  imagination.py's table built from their members.csv."""
  monkeypatch.setenv("JAXNAF_RUNS", str(tmp_path / "runs"))
  monkeypatch.setattr(pending, "RESULTS", str(tmp_path / "results"))
  fig2c = [r for r in pending.PLAN if r.group == "fig2c_gripper_single"][:2]
  head = "program,member,setting,seed,chunk,env_steps,episodes,train_return,imagined,test_return"
  for k, run in enumerate(fig2c):
    d = _fake_run(tmp_path / "runs", run, "complete", run.episodes, ckpt_steps=(300,))
    lines = [head]
    for seed in range(5):
      for ep in (1, 2, 3):
        test = f"{-10.0 + ep + seed + k:.1f}" if ep != 2 else ""
        lines.append(f"0,{seed},0,{seed},{ep - 1},{150 * ep},{ep},-5.0,0,{test}")
    (d / "members.csv").write_text("\n".join(lines) + "\n")
    (d / "results.md").write_text(f"# {run.name}\n")
  written = pending.collect()
  assert len(written) == 2
  out = tmp_path / "results" / "fig2c_gripper_single"
  assert sorted(os.listdir(out / fig2c[0].name)) == ["members.csv", "results.md", "sweep.json"]
  table = (out / "results.md").read_text()
  assert "| none | -5.00 ± 1.96 |" in table  # best over seeds 0-4: -7 + seed, at episode 3
  assert "| fitted | -4.00 ± 1.96 |" in table
  assert "pending.py collect (2 of 4 variants complete)" in table
  assert (out / "curves.png").exists() and (out / "runs" / "none-seed4.csv").exists()


def test_table1_rebuild_keeps_the_short_rows():
  """Collecting gripper rebuilds Table 1 with the rows it takes from shorter budgets, as
  docs/reproducing.md's command does (without them the table would lose three rows)."""
  cmd = pending.table1_command(os.path.join(pending.RESULTS, "table1_paper"))
  doc = open(os.path.join(pending.REPO, "docs", "reproducing.md")).read()
  for d in pending.TABLE1_INCLUDES:
    assert os.path.join(pending.RESULTS, d) in cmd
    assert f"--include experiments/results/{d}" in doc


def test_a_lost_runs_root_loses_nothing_committed(tmp_path, monkeypatch):
  """A new machine without the runs root: the collected variants count as complete (not
  started again), the next collect rebuilds the group's table over them as well, and the
  measured rates come from the ledger's copy in experiments/results."""
  monkeypatch.setenv("JAXNAF_RUNS", str(tmp_path / "runs"))
  monkeypatch.setattr(pending, "RESULTS", str(tmp_path / "results"))
  first, second = [r for r in pending.PLAN if r.group == "fig2c_gripper_single"][:2]
  head = "program,member,setting,seed,chunk,env_steps,episodes,train_return,imagined,test_return"
  for k, run in enumerate((first, second)):
    d = _fake_run(tmp_path / "runs", run, "complete", run.episodes)
    lines = [head] + [f"0,{s},0,{s},{ep - 1},{150 * ep},{ep},-5.0,0,{-10.0 + ep + s + k:.1f}"
                      for s in range(5) for ep in (1, 2)]
    (d / "members.csv").write_text("\n".join(lines) + "\n")
    with open(tmp_path / "runs" / "slices.jsonl", "a") as f:
      f.write(json.dumps({"run": f"{run.group}/{run.name}", "start": 1.0 + k, "wall_s": 3600.0,
                          "episodes_before": 0, "episodes_after": 100}) + "\n")
    if k == 0:  # the first collected, then its machine lost
      pending.collect()
      import shutil
      shutil.rmtree(tmp_path / "runs")
  assert pending.state(first) == "complete" and pending.episodes_done(first) == first.episodes
  assert pending.state(second) == "complete"  # from its run directory, here
  pending.collect()
  table = (tmp_path / "results" / "fig2c_gripper_single" / "results.md").read_text()
  assert "| none | -6.00 ± 1.96 |" in table and "| fitted | -5.00 ± 1.96 |" in table
  assert "(2 of 4 variants complete)" in table
  assert pending.rate(first) == (pytest.approx(100.0), "measured over 1 slice(s)")
  kept = [json.loads(x) for x in open(tmp_path / "results" / "slices.jsonl")]
  assert [s["run"].split("/")[1] for s in kept] == [first.name, second.name]


def test_collect_from_a_run_made_elsewhere(tmp_path, monkeypatch, capsys):
  """--from: a complete run of the plan's command (with options that change only where it
  ran) is collected; another command, or an unfinished run, is refused in one line."""
  monkeypatch.setenv("JAXNAF_RUNS", str(tmp_path / "runs"))
  monkeypatch.setattr(pending, "RESULTS", str(tmp_path / "results"))
  run = [r for r in pending.PLAN if r.group == "fig2c_gripper_single"][1]
  src = tmp_path / "gpu"
  src.mkdir()

  def write(status, argv):
    (src / "sweep.json").write_text(json.dumps({
        "status": status, "argv": list(argv),
        "programs": [{"episodes_done": 300, "wall_s": 404.0, "compile_s": 76.0}]}))
  rows = [f"0,{s},0,{s},0,150,1,-5.0,0,{-9.0 + s}" for s in range(5)]
  (src / "members.csv").write_text(
      "program,member,setting,seed,chunk,env_steps,episodes,train_return,imagined,"
      "test_return\n" + "\n".join(rows) + "\n")
  argv = [*run.argv, "--checkpoint-every", "1000", "--run-dir", "/tmp/x"]
  only = ["collect", "--only", f"{run.group}/{run.name}", "--from", str(src)]
  for status, bad_argv, needle in (
      ("running", argv, "the sweep is 'running', not complete"),
      ("complete", [a.replace("130", "100") for a in argv], "is not fig2c_gripper_single/"
       "fitted's command: it lacks {'--imagination-episodes': '130'}")):
    write(status, bad_argv)
    with pytest.raises(SystemExit) as e:
      pending.main(only)
    assert e.value.code == 2 and needle in capsys.readouterr().err
  write("complete", argv)
  assert pending.main(only) == 0
  assert pending.committed(run) and pending.state(run) == "complete"
  assert "| fitted | -7.00 ± 1.96 |" in (tmp_path / "results" / run.group / "results.md").read_text()


def test_command_prints_what_collect_from_accepts(tmp_path, monkeypatch, capsys):
  """`command` gives each pending run's whole command; a run directory made by it passes
  collect --from's check (the plan's options, nothing else that changes the numbers)."""
  monkeypatch.setenv("JAXNAF_RUNS", str(tmp_path / "runs"))
  monkeypatch.setattr(pending, "RESULTS", str(tmp_path / "results"))
  run = [r for r in pending.PLAN if r.group == "fig2c_gripper_single"][2]
  assert pending.main(["command", "--only", f"{run.group}/{run.name}"]) == 0
  line = capsys.readouterr().out.strip()
  argv = shlex.split(line)[3:]
  assert argv[:len(run.argv)] == list(run.argv)
  (tmp_path / "x").mkdir()
  (tmp_path / "x" / "sweep.json").write_text(json.dumps({"status": "complete", "argv": argv}))
  assert pending.foreign_error(run, str(tmp_path / "x")) is None


def test_divergence_table_finds_bars_and_q_above_the_ceiling(tmp_path, capsys):
  """experiments/divergence.py: per seed the first test reaching each bar and the first
  chunk whose mean Q exceeds the ceiling; a variant without members.csv says so; a
  variant without evals.csv is one line."""
  div = load_experiment("divergence")
  for v, tests, qs in (("a", [-30, -20, -15, -14], [-1, -2, 3, 5]),
                       ("b", [-30, -29, -28, -27], [-1, -1, -1, -1])):
    d = tmp_path / v
    d.mkdir()
    with open(d / "evals.csv", "w") as f:
      f.write("member,seed,episodes,test_return\n")
      for m in (0, 1):
        for i, t in enumerate(tests):
          f.write(f"{m},{m + 7},{10 * i + 1},{t if m == 0 else t - 100}\n")
    if v == "a":
      with open(d / "members.csv", "w") as f:
        f.write("member,episodes,q\n")
        for m in (0, 1):
          for i, q in enumerate(qs):
            f.write(f"{m},{i + 1},{q if m == 1 else -1}\n")
  out = div.table(str(tmp_path), ["a", "b"], [-15.0, -29.5], 0.0).splitlines()
  assert out[2] == "| a | 1: 21 | 1: 11 | 1: seed 8 (3) |"
  assert out[3] == "| b | 0 | 1: 11 | (not kept) |"
  with pytest.raises(SystemExit) as e:
    div.main([str(tmp_path), "--variants", "a,c"])
  assert e.value.code == 2 and "no evals.csv for c" in capsys.readouterr().err
