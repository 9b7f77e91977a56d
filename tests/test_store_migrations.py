"""Store migrations (Alembic): the revisions build exactly the tables of `orchestrator/store/schema.py`; stores of
every earlier schema, made by the released code (tests/fixtures/stores/), upgrade in place to the head revision
keeping their rows; an upgrade is one transaction (a revision that fails leaves the store as it was, on SQLite and
PostgreSQL); a store newer than the program is refused untouched."""
from __future__ import annotations

import shutil
import sqlite3
from pathlib import Path

import pytest
from alembic.autogenerate import compare_metadata
from alembic.migration import MigrationContext
from alembic.operations import Operations
from alembic.script import ScriptDirectory
from sqlalchemy import create_engine, inspect, text

from test_postgres_store import pg_url  # noqa: F401  (fixture: a fresh PostgreSQL schema per test)

from orchestrator.store import SCHEMA_VERSION, Base, Store, StoreError, versions

FIXTURES = Path(__file__).parent / "fixtures" / "stores"


@pytest.fixture(params=["sqlite", "postgresql"])
def url(request, tmp_path):
    if request.param == "sqlite":
        return f"sqlite:///{tmp_path / 'experiments.db'}"
    return request.getfixturevalue("pg_url")


def migrate_to(url: str, revision: str, legacy: bool = True) -> None:
    """Build a store at `revision` with the shipped migrations alone; `legacy`: without the alembic_version
    table, as the programs from before Alembic left their stores."""
    engine = create_engine(url)
    with engine.begin() as conn:
        ctx = MigrationContext.configure(conn, opts={
            "fn": lambda rev, _c: versions.scripts()._upgrade_revs(revision, rev)})
        with Operations.context(ctx):
            ctx.run_migrations()
        if legacy:
            conn.execute(text("DROP TABLE alembic_version"))
    engine.dispose()


def schema_differences(url: str) -> list:
    engine = create_engine(url)
    with engine.connect() as conn:
        diff = compare_metadata(MigrationContext.configure(conn), Base.metadata)
    engine.dispose()
    return diff


def revision_of(url: str) -> tuple[str, str]:
    engine = create_engine(url)
    with engine.connect() as conn:
        out = (conn.execute(text("SELECT version_num FROM alembic_version")).scalar(),
               conn.execute(text("SELECT value FROM meta WHERE key = 'schema_version'")).scalar())
    engine.dispose()
    return out


def test_one_head_and_the_revisions_build_the_schema_module(url):
    assert len(versions.scripts().get_heads()) == 1
    migrate_to(url, "head", legacy=False)
    assert schema_differences(url) == []
    assert revision_of(url) == (versions.head(), str(SCHEMA_VERSION))
    Store(url).close()          # a store the migrations built is at head: opened as it is


def test_a_new_store_is_stamped_at_head(url):
    Store(url).close()
    assert revision_of(url) == (versions.head(), str(SCHEMA_VERSION))
    assert schema_differences(url) == []


@pytest.mark.parametrize("revision", ["0001", "0002", "0003"])
def test_a_store_from_before_alembic_upgrades_in_place(url, revision):
    migrate_to(url, revision)
    engine = create_engine(url)
    with engine.begin() as conn:
        conn.execute(text("INSERT INTO experiments (name, protocol, benchmarks, config, updated_at) "
                          "VALUES ('e', 'p', '[\"eth3d\"]', '{}', 1.0)"))
        conn.execute(text("INSERT INTO nodes (key, kind, name, spec, deps, state, attempts, created_at) "
                          "VALUES ('k1', 'finetune', 'finetune:A', '{}', '[]', 'done', 1, 1.0)"))
    engine.dispose()
    store = Store(url)
    assert store.node("k1").state == "done" and store.experiment("e").benchmarks == ["eth3d"]
    store.close()
    assert schema_differences(url) == []
    assert revision_of(url) == (versions.head(), str(SCHEMA_VERSION))


def _failing_scripts(tmp_path: Path) -> ScriptDirectory:
    """The shipped migrations plus a revision on top that changes the schema, then fails."""
    folder = tmp_path / "migrations"
    shutil.copytree(versions.MIGRATIONS, folder, ignore=shutil.ignore_patterns("__pycache__"))
    (folder / "versions" / "9000_fails.py").write_text(
        "import sqlalchemy as sa\nfrom alembic import op\n"
        f"revision = '9000'\ndown_revision = {versions.head()!r}\nbranch_labels = None\ndepends_on = None\n\n"
        "def upgrade():\n    op.add_column('nodes', sa.Column('half_done', sa.Integer()))\n"
        "    op.create_table('also_half', sa.Column('x', sa.Integer(), primary_key=True))\n"
        "    raise RuntimeError('revision 9000 fails here')\n")
    return ScriptDirectory(str(folder))


def test_a_failed_upgrade_leaves_the_store_as_it_was(url, tmp_path, monkeypatch):
    migrate_to(url, "0002")
    before = inspect(create_engine(url))
    tables = set(before.get_table_names())
    columns = {t: [c["name"] for c in before.get_columns(t)] for t in tables}
    failing = _failing_scripts(tmp_path)
    monkeypatch.setattr(versions, "scripts", lambda: failing)
    with pytest.raises(StoreError, match="revision 9000 fails here.*left as it was"):
        Store(url)
    after = inspect(create_engine(url))
    assert set(after.get_table_names()) == tables            # no alembic_version, no half-made table
    assert {t: [c["name"] for c in after.get_columns(t)] for t in tables} == columns   # no basis, no half_done
    engine = create_engine(url)
    with engine.connect() as conn:
        assert conn.execute(text("SELECT value FROM meta WHERE key = 'schema_version'")).scalar() == "1"
    engine.dispose()
    monkeypatch.undo()
    Store(url).close()                                        # the shipped revisions then upgrade it
    assert schema_differences(url) == []


def test_a_store_of_an_unknown_revision_is_refused_untouched(url):
    Store(url).close()
    engine = create_engine(url)
    with engine.begin() as conn:
        conn.execute(text("UPDATE alembic_version SET version_num = 'f00d'"))
    engine.dispose()
    with pytest.raises(StoreError, match="revision f00d.*newer than this program.*left untouched"):
        Store(url)
    assert revision_of(url) == ("f00d", str(SCHEMA_VERSION))


FIXTURE_STORES = sorted(FIXTURES.glob("*.db"))


@pytest.mark.parametrize("fixture", FIXTURE_STORES, ids=[f.stem for f in FIXTURE_STORES])
def test_each_released_store_upgrades_in_place(fixture, tmp_path):
    path = tmp_path / "experiments.db"
    shutil.copy(fixture, path)
    with sqlite3.connect(path) as con:
        counts = {t: con.execute(f"SELECT count(*) FROM {t}").fetchone()[0]
                  for t in ("nodes", "evaluations", "image_metrics", "experiment_nodes", "rankings")}
        done = con.execute("SELECT count(*) FROM nodes WHERE state = 'done'").fetchone()[0]
    url = f"sqlite:///{path}"
    store = Store(url)
    assert store.counts()["done"] == done > 0
    assert len(store.evaluations()) == counts["evaluations"] > 0
    exp = store.experiment()
    assert store.ranking(exp.id) is not None and len(store.links(exp.id)) == counts["experiment_nodes"]
    store.close()
    assert schema_differences(url) == []
    assert revision_of(url) == (versions.head(), str(SCHEMA_VERSION))
    with sqlite3.connect(path) as con:
        assert {t: con.execute(f"SELECT count(*) FROM {t}").fetchone()[0] for t in counts} == counts



def test_every_earlier_schema_has_a_fixture_store():
    """One store per released schema: revisions 0001, 0002 and 0003 (see tests/fixtures/stores/README.md)."""
    versions_made = {}
    for fixture in FIXTURE_STORES:
        with sqlite3.connect(fixture) as con:
            tables = {r[0] for r in con.execute("SELECT name FROM sqlite_master WHERE type = 'table'")}
            version = int(con.execute("SELECT value FROM meta WHERE key = 'schema_version'").fetchone()[0])
        versions_made[fixture.stem] = versions._legacy_revision(version, tables)
        assert fixture.stat().st_size < 1 << 20
    assert sorted(versions_made.values()) == ["0001", "0002", "0003"]
