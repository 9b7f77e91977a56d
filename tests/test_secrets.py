"""A store URL's password is never printed, stored in the experiment row or written to a run folder; the URL may
come from $STEREO_STORE_URL or from the file `store.url_file` names."""
from __future__ import annotations

import json
import os
import re
import subprocess
import sys
from pathlib import Path

import pytest
from sqlalchemy import create_engine, inspect, text

from orchestrator.secrets import mask_url, redact, register_url
from orchestrator_data import tiny_experiment
from test_postgres_store import pg_url  # noqa: F401  (fixture: a fresh PostgreSQL schema per test)

REPO = Path(__file__).resolve().parents[1]
PASSWORD = "Zq9-xK7-pw"


def _cli(*args, env=None, timeout=300):
    env = dict(os.environ, PYTHONPATH=str(REPO), OMP_NUM_THREADS="1", **(env or {}))
    return subprocess.run([sys.executable, "-m", "orchestrator", *args], capture_output=True, text=True, env=env,
                          cwd=REPO, timeout=timeout)


def _files_holding(root: Path, secret: str) -> list[str]:
    return [str(p) for p in root.rglob("*") if p.is_file() and secret.encode() in p.read_bytes()]


def test_urls_are_masked_and_registered_passwords_redacted():
    url = f"postgresql+psycopg://user:{PASSWORD}@db.example:5432/results"
    assert mask_url(url) == "postgresql+psycopg://user:***@db.example:5432/results"
    assert mask_url("sqlite:////tmp/x.db") == "sqlite:////tmp/x.db"
    register_url(url)
    assert redact(f'connection to "db.example" failed for {PASSWORD}!') == 'connection to "db.example" failed for ***!'
    assert redact("mysql://a:b%40c@h/d") == "mysql://a:***@h/d"


def test_an_unreachable_store_named_by_url_file_is_reported_without_its_password(tmp_path):
    secret = tmp_path / "store-url"
    secret.write_text(f"postgresql+psycopg://someone:{PASSWORD}@127.0.0.1:9/nothing\n")
    cfg = tiny_experiment(tmp_path, train=("alpha",), benchmarks=(("bench1", "eth3d"),),
                          extra={"store": {"url_file": str(secret), "retry_seconds": 1}})
    for args in (["status", "--json"], ["rank", "--quiet", "--json"]):
        out = _cli("--config", str(cfg), *args)
        assert out.returncode in (1, 2), out.stderr[-2000:]
        assert PASSWORD not in out.stdout + out.stderr
        assert "someone:***@127.0.0.1:9/nothing" in out.stderr, out.stderr[-2000:]
    missing = tiny_experiment(tmp_path / "m", train=("alpha",), benchmarks=(("bench1", "eth3d"),),
                              extra={"store": {"url_file": str(tmp_path / "absent")}})
    out = _cli("--config", str(missing), "status")
    assert out.returncode == 2 and "key store.url_file" in out.stderr and "absent" in out.stderr


@pytest.mark.slow
def test_the_environment_url_wins_and_no_password_reaches_rows_outputs_or_run_folders(tmp_path):
    """$STEREO_STORE_URL names the SQLite store; the configuration's own URL (with a password) is kept out of
    the experiment row, the outputs and the run folders."""
    db = tmp_path / "env.db"
    cfg = tiny_experiment(tmp_path, train=("alpha",), benchmarks=(("bench1", "eth3d"),),
                          extra={"store": f"postgresql+psycopg://someone:{PASSWORD}@127.0.0.1:9/nothing"})
    env = {"STEREO_STORE_URL": f"sqlite:///{db}"}
    outputs = [_cli("--config", str(cfg), "rank", "--quiet", "--json", env=env)]
    assert outputs[0].returncode == 0, outputs[0].stderr[-3000:]
    outputs += [_cli("--config", str(cfg), *args, env=env) for args in (["status", "--json"],
                                                                         ["export", "--format", "json"])]
    assert all(o.returncode == 0 for o in outputs), [o.stderr[-1000:] for o in outputs]
    assert json.loads(outputs[1].stdout)["store"] == f"sqlite:///{db}"
    assert not any(PASSWORD in o.stdout + o.stderr for o in outputs)
    assert db.read_bytes().find(PASSWORD.encode()) == -1
    row = create_engine(f"sqlite:///{db}").connect().execute(text("select config from experiments")).scalar()
    assert "someone:***@127.0.0.1:9/nothing" in row and PASSWORD not in row
    assert _files_holding(tmp_path / "results", PASSWORD) == []


@pytest.mark.slow
def test_a_postgresql_password_appears_nowhere(tmp_path, pg_url):  # noqa: F811
    url = re.sub(r"://([^:/@]+):[^@]*@", rf"://\1:{PASSWORD}@", pg_url)   # trust auth: any password connects
    assert PASSWORD in url
    secret = tmp_path / "store-url"
    secret.write_text(url + "\n")
    cfg = tiny_experiment(tmp_path, train=("alpha",), benchmarks=(("bench1", "eth3d"),),
                          extra={"store": {"url_file": str(secret)}})
    outputs = [_cli("--config", str(cfg), *args) for args in (["rank", "--quiet", "--json"], ["status", "--json"],
                                                              ["export", "--format", "json"])]
    assert all(o.returncode == 0 for o in outputs), [o.stderr[-2000:] for o in outputs]
    assert "***@" in json.loads(outputs[1].stdout)["store"]
    assert not any(PASSWORD in o.stdout + o.stderr for o in outputs)
    engine = create_engine(pg_url)
    with engine.connect() as con:
        tables = inspect(con).get_table_names()
        assert "experiments" in tables
        dump = "".join(str(r) for t in tables for r in con.execute(text(f'select * from "{t}"')))
    assert PASSWORD not in dump and "Zq9" not in dump
    assert _files_holding(tmp_path / "results", PASSWORD) == []
    engine.dispose()


def test_one_commands_password_does_not_mask_the_next_commands_output(tmp_path):
    from orchestrator.cli import main
    from orchestrator.secrets import redact, register_url
    register_url("postgresql+psycopg://user:stereo@127.0.0.1:1/db")
    assert redact("protocol stereo-anything") == "protocol ***-anything"      # within that command: masked
    assert main(["--config", str(tmp_path / "missing.yaml"), "config", "check"]) == 2
    assert redact("protocol stereo-anything") == "protocol stereo-anything"   # a new command starts afresh


LONG = "Kp4-vN8q-Tz2w-Hs6y-Lb1m-Rc9x-Fd3j-Wg7e-Ua5t-Qy0o-Ep2i-Mh8k"   # longer than PyYAML's context snippets


@pytest.mark.parametrize("password", ["S3cretPW", LONG, "p@ss:wo%rd!"])
def test_a_password_in_a_value_that_does_not_parse_is_masked_in_every_piece(tmp_path, capsys, password):
    """PyYAML's error context cuts the value (`alice:S3cr ...`, `... lice:S3cretPW@127`): no piece of the
    password of 4 characters or more may reach the message, whether written plainly or URL-encoded."""
    from urllib.parse import quote

    from orchestrator.cli import main
    cfg = tiny_experiment(tmp_path, train=("alpha",), benchmarks=(("bench1", "eth3d"),))
    for shown in {password, quote(password, safe="")}:
        value = f"[postgresql+psycopg://alice:{shown}@127.0.0.1:5432/results"
        assert main(["--config", str(cfg), "--set", f"store.url={value}", "config", "check"]) == 2
        err = capsys.readouterr().err
        assert "cannot parse value" in err and "alice:***@127.0.0.1" in err, err
        for text in {password, shown}:
            pieces = {text[i:i + 4] for i in range(len(text) - 3)}
            assert not [p for p in pieces if p in err], err


def test_pieces_of_a_registered_password_are_masked_where_they_stand_alone():
    from orchestrator.secrets import forget_passwords
    forget_passwords()
    register_url(f"postgresql://bob:{LONG}@db:5432/x")
    assert redact(f"got ... {LONG[20:]}@db and {LONG[:9]} ...") == "got ... ***@db and *** ..."
    assert redact(f"middle {LONG[10:30]} cut") == "middle *** cut"
    assert redact("Kp4-vN8q inside wordsKp4-vN8qx stay") == "*** inside wordsKp4-vN8qx stay"
    assert redact("nothing of it here: stereo-anything") == "nothing of it here: stereo-anything"
    assert redact("url sqlite:////tmp/x.db and mysql://u:other-pw@h/d") == "url sqlite:////tmp/x.db and mysql://u:***@h/d"
    assert redact("later other-pw alone") == "later *** alone"   # a URL's password seen once is known from then on
    forget_passwords()


def test_a_traceback_and_a_driver_message_carry_no_password(tmp_path, capsys, monkeypatch):
    """Whatever prints it (a bug's traceback, a message of the database driver), the password is masked."""
    from orchestrator import cli
    from orchestrator.cli import main
    url = f"postgresql+psycopg://alice:{LONG}@127.0.0.1:9/results"

    def boom(args):
        print(f'driver: password authentication failed near "{LONG[:30]}"', file=sys.stderr)
        raise RuntimeError(f"unexpected state for {url.replace('alice:', '')} ... {LONG[-25:]}")

    real = cli.parse_args
    monkeypatch.setattr(cli, "parse_args", lambda argv: setattr(ns := real(argv), "func", boom) or ns)
    assert main(["--store", url, "status"]) == 1
    out = capsys.readouterr()
    assert "RuntimeError" in out.err and "Traceback" in out.err
    assert not [LONG[i:i + 4] for i in range(len(LONG) - 3) if LONG[i:i + 4] in out.out + out.err], out.err
