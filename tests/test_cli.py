"""The command line as a user meets it: help, --version, typo suggestions, global options on either side of the
command, shell completion (argcomplete's own protocol), `config show|check`, how every command finds the
experiment of a folder, and `status` (summary per kind, natural plan order, filters)."""
from __future__ import annotations

import contextlib
import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
import yaml

from orchestrator.cli import build_parser, main
from orchestrator.store import Store

sys.path.insert(0, str(Path(__file__).parent))
from orchestrator_data import tiny_experiment  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
ORCHESTRATE = [sys.executable, "-m", "orchestrator"]


def _cli(*args, cwd=REPO, env=None):
    environ = dict(os.environ, PYTHONPATH=str(REPO), **(env or {}))
    return subprocess.run([*ORCHESTRATE, *args], capture_output=True, text=True, cwd=cwd, env=environ, timeout=120)


def _run(capsys, *argv):
    try:
        code = main(list(argv))
    except SystemExit as exc:
        code = exc.code
    out = capsys.readouterr()
    return code, out.out, out.err


def test_bare_orchestrate_prints_the_help_and_version_names_the_commit():
    bare = _cli()
    assert bare.returncode == 0 and "usage: orchestrate" in bare.stdout and "status" in bare.stdout
    version = _cli("--version")
    commit = subprocess.run(["git", "rev-parse", "HEAD"], cwd=REPO, capture_output=True, text=True).stdout.strip()
    assert version.returncode == 0
    assert version.stdout.startswith("orchestrate 0.") and f"commit {commit[:12]}" in version.stdout


def test_typos_get_a_suggestion(capsys):
    code, _, err = _run(capsys, "stauts")
    assert code == 2 and "did you mean status" in err
    code, _, err = _run(capsys, "status", "--jsno")
    assert code == 2 and "did you mean --json" in err
    code, _, err = _run(capsys, "datasets", "chek")
    assert code == 2 and "did you mean check" in err


def test_help_texts_state_no_empty_defaults_and_no_python_names():
    from orchestrator.cli import _parsers
    parser = build_parser()
    sub = next(a for a in parser._actions if a.dest == "command")
    helps = {p.prog: p.format_help() for p in _parsers(sub)}
    assert {"orchestrate status", "orchestrate datasets check", "orchestrate config show"} <= set(helps)
    for name, text in helps.items():
        assert "(default: None)" not in text and "(default: False)" not in text, name
        assert "stereo.models" not in text and "function" not in text, name
        assert "global options (before or after the command)" in text, name
    json_helps = {a.help for p in _parsers(sub) for a in p._actions if "--json" in a.option_strings}
    assert all(h.startswith("print one JSON object on stdout") for h in json_helps), json_helps


def test_completion_script_and_completing_a_command(tmp_path):
    script = subprocess.run([str(Path(sys.executable).parent / "register-python-argcomplete"), "orchestrate"],
                            capture_output=True, text=True)
    assert script.returncode == 0 and "complete" in script.stdout and "orchestrate" in script.stdout

    def complete(line: str) -> list[str]:
        out = tmp_path / "completions"
        done = _cli(env={"_ARGCOMPLETE": "1", "_ARGCOMPLETE_IFS": "\n", "COMP_LINE": line,
                         "COMP_POINT": str(len(line)), "_ARGCOMPLETE_STDOUT_FILENAME": str(out)})
        assert done.returncode == 0, done.stderr
        return out.read_text().split()
    assert complete("orchestrate sta") == ["status"]
    assert set(complete("orchestrate status --ki")) == {"--kind"}
    assert "check" in complete("orchestrate config ")


# ---------------------------------------------------------------------------------------- a stored experiment

def _experiment(base: Path, name: str, *, demo: bool) -> Path:
    """A configuration named `name`, as `demo` (RESULTS/demo.yaml, results '.') or as experiments.yaml."""
    cfg = yaml.safe_load(tiny_experiment(base, name=name).read_text())
    if demo:
        path = base / "results" / "demo.yaml"
        path.parent.mkdir(exist_ok=True)
        cfg["results"] = "."
    else:
        path = base / "experiments.yaml"
    path.write_text(yaml.safe_dump(cfg))
    return path


MIXES = 11


def _store_nodes(url: str, experiment: str) -> None:
    """An experiment's nodes in several states: pretrain done (10 iterations in 5 s), 11 mixes of which mix:2
    failed, mix:10 running and the rest pending or done, and two evaluations."""
    store = Store(url)
    exp = store.upsert_experiment(experiment, "stereo-anything", ["eth3d"], {"experiment": experiment})
    nodes = [{"key": "p0", "kind": "pretrain", "name": "pretrain:SF", "spec": {"schedule": {"iters": 10}},
              "deps": [], "role": "baseline", "label": "SF", "datasets": ["SF"]}]
    nodes += [{"key": f"m{k}", "kind": "mix", "name": f"mix:{k}", "spec": {"schedule": {"iters": 20}},
               "deps": ["p0"], "role": "mix", "label": f"MIX {k}", "datasets": ["a"], "k": k}
              for k in range(1, MIXES + 1)]
    nodes += [{"key": f"e{i}", "kind": "evaluate", "name": f"eval:MIX{k}@eth3d", "spec": {}, "deps": [f"m{k}"],
               "role": "eval", "label": f"MIX{k}@eth3d", "datasets": ["a"]} for i, k in enumerate((10, 9))]
    store.add_nodes(nodes, exp)
    from sqlalchemy import update
    from orchestrator.store.schema import Node
    for key, state in (("p0", "done"), ("m1", "done"), ("m2", "failed"), ("m10", "running")):
        assert store.claim(key, "test", 600)
        if state != "running":
            store.finish(key, "test", state, result={}, error="boom\nsecond line" if state == "failed" else None)
    with store.session() as s:   # durations as if measured: pretrain 10 it in 5 s, mix:1 20 it in 10 s
        s.execute(update(Node).where(Node.key.in_(["p0", "m1"])).values(seconds=5.0))
        s.execute(update(Node).where(Node.key == "m1").values(seconds=10.0))
    store.close()


@pytest.fixture
def demo_folder(tmp_path):
    """A working folder like the README's after `orchestrate demo`: experiments.yaml (never run) beside
    results/demo.yaml whose experiment the store holds."""
    _experiment(tmp_path, "paper", demo=False)
    _experiment(tmp_path, "demo-x", demo=True)
    _store_nodes(f"sqlite:///{(tmp_path / 'results' / 'experiments.db').resolve()}", "demo-x")
    return tmp_path


def test_every_command_finds_the_demo_experiment_of_the_folder(demo_folder):
    """One rule for every command (issue 17): experiments.yaml here means the paper's experiment, for `status`
    as for `rank`; the demo is --config results/demo.yaml or --results results, which the refusal names."""
    here = _cli("status", "--json", cwd=demo_folder)
    assert here.returncode == 2 and here.stderr.startswith("configuration: experiments.yaml")
    assert "it holds 'demo-x'" in here.stderr and "choose the demo with --config" in here.stderr
    for options in (["--config", "results/demo.yaml"], ["--results", "results"]):
        status = _cli(*options, "status", "--json", cwd=demo_folder)
        assert status.returncode == 0, status.stderr
        assert json.loads(status.stdout)["experiment"] == "demo-x"
        assert status.stderr.splitlines()[0].startswith("configuration: results/demo.yaml (")
        logs = _cli(*options, "logs", "mix:2", cwd=demo_folder)
        assert logs.returncode == 0 and "boom" in logs.stderr
        shown = _cli(*options, "config", "show", "--json", cwd=demo_folder)
        assert json.loads(shown.stdout)["config"]["experiment"] == "demo-x"
    inside = _cli("status", "--json", cwd=demo_folder / "results")          # from inside the results folder
    assert inside.returncode == 0 and json.loads(inside.stdout)["experiment"] == "demo-x"


def test_nothing_here_names_what_it_looked_for_and_the_command_that_makes_it(tmp_path):
    _experiment(tmp_path, "paper", demo=False)
    done = _cli("status", cwd=tmp_path)
    assert done.returncode == 2
    assert "experiments.db" in done.stderr and "orchestrate rank" in done.stderr
    Store(f"sqlite:///{(tmp_path / 'results' / 'experiments.db').resolve()}").close()   # a store, but empty
    for command in ("export", "report", "logs mix:1"):
        done = _cli(*command.split(), cwd=tmp_path)
        assert done.returncode == 2, command
        assert "experiments.yaml" in done.stderr and "orchestrate rank" in done.stderr, (command, done.stderr)


def test_global_options_after_the_command_mean_the_same(demo_folder, capsys):
    # (--all: the hand-made nodes are not of the configuration's plan, which `status` shows by default)
    before = _run(capsys, "--results", str(demo_folder / "results"), "status", "--all", "--json")
    after = _run(capsys, "status", "--all", "--json", "--results", str(demo_folder / "results"))
    assert before[0] == after[0] == 0
    def states(out):
        return [(n["name"], n["state"]) for n in json.loads(out)["nodes"]]   # (a running node's time moves on)
    assert states(before[1]) == states(after[1]) and len(states(after[1])) == 1 + MIXES + 2
    code, out, _ = _run(capsys, "--set", "seed=3", "config", "show", "--json", "--set", "schedule.mix.iters=9",
                        "--results", str(demo_folder / "results"))
    shown = json.loads(out)["config"]
    assert code == 0 and shown["seed"] == 3 and shown["schedule"]["mix"]["iters"] == 9


def test_config_show_lists_the_keys_rank_plans_and_check_validates(demo_folder, capsys):
    from orchestrator.config import load_config
    from orchestrator.planning.plan import Planner
    cfg = demo_folder / "experiments.yaml"
    plan, base, singles = Planner(load_config(cfg)).rank_plan()
    code, out, _ = _run(capsys, "--config", str(cfg), "config", "show", "--json")
    assert code == 0
    assert {n["name"]: n["key"] for n in json.loads(out)["nodes"]} == {n.name: n.key for n in plan}
    code, out, _ = _run(capsys, "--config", str(cfg), "config", "check")
    assert code == 0 and "ok" in out and f"{len(plan)} nodes planned" in out
    code, _, err = _run(capsys, "--config", str(cfg), "config", "check", "--set", "model.name=no-such-model")
    assert code == 2 and "no-such-model" in err


def test_status_summary_natural_order_and_filters(demo_folder, capsys):
    """(--all: the store's hand-made nodes are not of the configuration's plan, which `status` shows by default:
    there, none of them is shown and they are counted as another run's.)"""
    results = str(demo_folder / "results")
    code, out, _ = _run(capsys, "--results", results, "status", "--json")
    assert json.loads(out)["nodes"] == [] and json.loads(out)["other_nodes"] == 1 + MIXES + 2
    status = lambda *a: _run(capsys, "--results", results, "status", "--all", *a)  # noqa: E731
    code, out, _ = status("--json")
    table = json.loads(out)
    names = [n["name"] for n in table["nodes"]]
    assert names == (["pretrain:SF"] + [f"mix:{k}" for k in range(1, MIXES + 1)]
                     + ["eval:MIX9@eth3d", "eval:MIX10@eth3d"])
    summary = {s["kind"]: s for s in table["summary"]}
    assert {k: (s["done"], s["running"], s["failed"], s["pending"]) for k, s in summary.items()} == {
        "pretrain": (1, 0, 0, 0), "mix": (1, 1, 1, 8), "evaluate": (0, 0, 0, 2)}
    # measured mix speed: 20 iterations in 10 s = 2 it/s; 8 pending + 1 running (no log yet) mixes of 20 it
    assert summary["mix"]["eta_s"] == pytest.approx(9 * 20 / 2)
    assert summary["evaluate"]["eta_s"] is None                      # no evaluation measured yet
    code, out, _ = status("--json", "--kind", "mix", "--state", "pending")
    assert [n["name"] for n in json.loads(out)["nodes"]] == [f"mix:{k}" for k in (3, 4, 5, 6, 7, 8, 9, 11)]
    code, out, _ = status("--failed", "--json")
    assert [n["name"] for n in json.loads(out)["nodes"]] == ["mix:2"]
    code, out, _ = status()
    assert code == 0 and max(map(len, out.splitlines())) <= 100
    assert out.index("mix:2 ") < out.index("mix:10 ") and "boom" in out


def test_logs_prints_the_training_log_and_follows_a_running_node(demo_folder):
    import time
    log = demo_folder / "results" / "runs" / "m10" / "log.jsonl"
    log.parent.mkdir(parents=True)
    log.write_text(json.dumps({"iter": 5, "loss": 0.25, "lr": 1e-3, "it_s": 2.5, "eta_s": 6.0}) + "\n")
    shown = _cli("logs", "mix:10", cwd=demo_folder)
    assert shown.returncode == 0, shown.stderr
    assert shown.stdout.split("\n")[1].split() == ["5", "0.2500", "1.000e-03", "2.50", "0:06"]
    follow = subprocess.Popen([*ORCHESTRATE, "logs", "mix:10", "-f"], cwd=demo_folder, text=True,
                              stdout=subprocess.PIPE, stderr=subprocess.PIPE, env=dict(os.environ, PYTHONPATH=str(REPO)))
    try:
        time.sleep(3)
        with open(log, "a") as fh:
            fh.write(json.dumps({"iter": 6, "loss": 0.125, "lr": 5e-4, "it_s": 2.0, "eta_s": 1.0}) + "\n")
        store = Store(f"sqlite:///{(demo_folder / 'results' / 'experiments.db').resolve()}")
        store.finish("m10", "test", "done", result={})
        store.close()
        out, _ = follow.communicate(timeout=30)             # ends by itself once the node is done
    finally:
        follow.kill()
    assert [line.split()[0] for line in out.splitlines()[1:]] == ["5", "6"]


def test_config_show_never_prints_a_store_password(demo_folder, capsys):
    cfg = demo_folder / "experiments.yaml"
    data = yaml.safe_load(cfg.read_text())
    data["store"] = {"url": "postgresql+psycopg://me:s3cret@db.example/stereo"}
    cfg.write_text(yaml.safe_dump(data))
    for extra in ([], ["--json"]):
        code, out, _ = _run(capsys, "--config", str(cfg), "config", "show", *extra)
        assert "s3cret" not in out and "db.example/stereo" in out


def test_json_failure_is_one_object_on_stdout_and_an_unreachable_store_exits_1(tmp_path, capsys):
    """`--json` promises one object on stdout: a failing command prints {"error", "exit"} (a user error, a bad
    command line, an unreachable store); an unreachable store is exit status 1 as README and ARCHITECTURE say,
    also when it is unreachable from the first connection."""
    cfg = tiny_experiment(tmp_path, train=("alpha",), benchmarks=(("bench1", "eth3d"),),
                          extra={"store": {"url": "postgresql+psycopg://u:pw-9x7Q@127.0.0.1:9/none",
                                           "retry_seconds": 1}})
    for args, code, words in ((["status"], 1, "unreachable"), (["rank"], 1, "unreachable"),
                              (["--results", str(tmp_path / "none"), "report"], 2, "no store"),
                              (["status", "--jsn"], 2, "did you mean --json")):
        config = [] if "--results" in args else ["--config", str(cfg)]
        with pytest.raises(SystemExit) if "--jsn" in args else contextlib.nullcontext() as stopped:
            rc = main(config + args + ["--json"])
        rc = stopped.value.code if "--jsn" in args else rc
        out, err = capsys.readouterr()
        assert rc == code, err
        failure = json.loads(out)
        assert failure["exit"] == code and words in failure["error"] and "pw-9x7Q" not in out + err
        assert "Traceback" not in err
