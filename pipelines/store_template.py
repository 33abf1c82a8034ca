"""A new sqlite MLflow store from a cached empty one, instead of 1-2 s of migrations.

MLflow builds a new sqlite store by running every Alembic migration since its first
schema (about 60 of them in MLflow 3.x): 1-2 s of CPU before the first run can be created,
on every fresh folder.  The schema depends only on the installed MLflow, so doeflow keeps
one empty store that MLflow itself migrated, per MLflow version, in its cache folder
(``$DOEFLOW_CACHE_DIR``, else ``$XDG_CACHE_HOME/doeflow``, else ``~/.cache/doeflow``), and
copies it into place for the next new store.  The copy holds no experiment: MLflow creates
its ``Default`` experiment on opening it, with the artifact location of the new store.

The first new store on a machine is migrated by MLflow as usual and then kept.  A template
whose schema revision is not the head of the installed MLflow's migrations is removed and
the store migrated instead; a cache folder that cannot be written is skipped.
"""

from __future__ import annotations

import os
import re
import sqlite3
from pathlib import Path

__all__ = ["cache_dir", "new_store_path", "copy_template", "keep_template", "discard"]


def cache_dir() -> Path:
    """doeflow's cache folder (not created here)."""
    if os.environ.get("DOEFLOW_CACHE_DIR"):
        return Path(os.environ["DOEFLOW_CACHE_DIR"])
    base = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
    return Path(base) / "doeflow"


def new_store_path(tracking_uri: str) -> Path | None:
    """The file of a sqlite store that does not exist yet (None for anything else)."""
    prefix = "sqlite:///"
    if not tracking_uri.startswith(prefix) or "?" in tracking_uri:
        return None
    path = Path(tracking_uri[len(prefix):])
    return None if not path.name or path.exists() else path


def _template() -> Path:
    from importlib import metadata

    return cache_dir() / f"mlflow-{metadata.version('mlflow')}-empty-store.sqlite"


def mlflow_head() -> set[str]:
    """The head revision(s) of MLflow's migrations: those no migration names as its parent.

    Read from the migration files' text, as Alembic defines a head, without importing them.
    """
    import mlflow.store.db_migrations as migrations

    revisions, parents = set(), set()
    for path in (Path(migrations.__file__).parent / "versions").glob("*.py"):
        text = path.read_text(encoding="utf-8")
        revision = re.search(r"^revision\s*=\s*[\"']([0-9A-Za-z_]+)[\"']", text, re.MULTILINE)
        parent = re.search(r"^down_revision\s*=\s*(.+)$", text, re.MULTILINE)
        if revision:
            revisions.add(revision.group(1))
        if parent:
            parents.update(re.findall(r"[\"']([0-9A-Za-z_]+)[\"']", parent.group(1)))
    return revisions - parents


def _revision(path: Path) -> str | None:
    try:
        with sqlite3.connect(f"file:{path}?mode=ro", uri=True) as db:
            row = db.execute("SELECT version_num FROM alembic_version").fetchone()
        db.close()
    except sqlite3.Error:
        return None
    return row[0] if row else None


def _backup(source: Path, target: Path) -> None:
    """A consistent copy of one sqlite file into a new one (``target`` is replaced)."""
    with sqlite3.connect(source) as src, sqlite3.connect(target) as dst:
        src.backup(dst)
    src.close()
    dst.close()


def copy_template(path: Path) -> bool:
    """Create the store file ``path`` from the cached template; False when there is none.

    The copy is made beside ``path`` and linked into place, so a store that appeared
    meanwhile (another study in the same folder) is never overwritten.
    """
    template = _template()
    if not template.exists() or not path.parent.is_dir():
        return False
    if _revision(template) not in mlflow_head():  # damaged, or not MLflow's current schema
        template.unlink(missing_ok=True)
        return False
    tmp = path.with_name(f".{path.name}.tmp{os.getpid()}")
    try:
        _backup(template, tmp)
        os.link(tmp, path)
    except (OSError, sqlite3.Error):
        return False
    finally:
        tmp.unlink(missing_ok=True)
    return True


def keep_template(path: Path) -> None:
    """Keep the store MLflow just created and migrated at ``path`` as the template.

    Its experiments are removed from the copy (MLflow recreates ``Default`` with the
    location of each new store).  Failures are ignored: the cache only saves time.
    """
    template = _template()
    tmp = template.with_name(f".{template.name}.tmp{os.getpid()}")
    try:
        template.parent.mkdir(parents=True, exist_ok=True)
        _backup(path, tmp)
        with sqlite3.connect(tmp) as db:
            for table in ("experiment_tags", "experiments"):
                db.execute(f"DELETE FROM {table}")  # noqa: S608 - fixed table names
        db.close()
        os.replace(tmp, template)
    except (OSError, sqlite3.Error):
        tmp.unlink(missing_ok=True)


def discard(path: Path) -> None:
    """Remove a copied store MLflow refused, and the template it came from."""
    path.unlink(missing_ok=True)
    _template().unlink(missing_ok=True)
