"""The crawl state in SQLite: parameters, queue, visited, done, failed.

Every change is one transaction, so a crash, Ctrl-C or ``kill -9`` at any
moment leaves a consistent state: a panorama is either done (its files were
written, atomically, before it was marked) or still queued. Panoramas that
were in flight are simply queued again on resume.

Queue order is breadth-first and deterministic: by depth (the number of links
from a seed, lowered when a shorter path turns up) and then by pano id.
"""

from __future__ import annotations

import json
import sqlite3
from pathlib import Path

from perloc.errors import PerlocError

STATE_FILE = "crawl_state.sqlite"
SCHEMA_VERSION = 1

# statuses
QUEUED, DONE, FAILED, OUTSIDE, FILTERED, TRIMMED = (
    "queued", "done", "failed", "outside", "filtered", "trimmed")


class StateError(PerlocError):
    """A crawl state file that cannot be used."""


class CrawlState:
    def __init__(self, path: str | Path, params: dict | None = None) -> None:
        """Open (``params`` None: it must exist) or create the state file."""
        self.path = Path(path)
        exists = self.path.exists()
        if not exists and params is None:
            raise StateError(f"{self.path}: no crawl state here (nothing to resume)")
        try:
            self.db = sqlite3.connect(self.path, isolation_level=None)
            self.db.execute("PRAGMA journal_mode=WAL")
            self.db.execute("PRAGMA synchronous=NORMAL")
            if exists:
                self._check()
            else:
                self._create(params or {})
        except sqlite3.DatabaseError as exc:
            raise StateError(f"{self.path}: not a perloc crawl state ({exc})") from None

    def _create(self, params: dict) -> None:
        with self.db:
            self.db.execute("BEGIN")
            self.db.executescript("""
                CREATE TABLE meta (key TEXT PRIMARY KEY, value TEXT NOT NULL);
                CREATE TABLE panos (
                    pano_id TEXT PRIMARY KEY,
                    depth INTEGER NOT NULL,
                    status TEXT NOT NULL,
                    reason TEXT,
                    metadata TEXT,
                    files TEXT
                );
                CREATE INDEX panos_queue ON panos (status, depth, pano_id);
            """)
            self.db.execute("INSERT INTO meta VALUES ('schema', ?)", (str(SCHEMA_VERSION),))
            self.db.execute("INSERT INTO meta VALUES ('params', ?)",
                            (json.dumps(params, sort_keys=True),))
            self.db.execute("INSERT INTO meta VALUES ('finished', '0')")

    def _check(self) -> None:
        rows = dict(self.db.execute("SELECT key, value FROM meta").fetchall())
        if rows.get("schema") != str(SCHEMA_VERSION) or "params" not in rows:
            raise StateError(
                f"{self.path}: not a perloc crawl state (schema {rows.get('schema')})")
        json.loads(rows["params"])
        self.db.execute("SELECT count(*) FROM panos").fetchone()

    @property
    def params(self) -> dict:
        row = self.db.execute("SELECT value FROM meta WHERE key='params'").fetchone()
        return json.loads(row[0])

    def set_params(self, params: dict) -> None:
        with self.db:
            self.db.execute("UPDATE meta SET value=? WHERE key='params'",
                            (json.dumps(params, sort_keys=True),))

    @property
    def finished(self) -> bool:
        return self.db.execute("SELECT value FROM meta WHERE key='finished'").fetchone()[0] == "1"

    def set_finished(self, value: bool = True) -> None:
        self.db.execute("UPDATE meta SET value=? WHERE key='finished'", ("1" if value else "0",))

    def enqueue(self, pano_ids: list[str], depth: int) -> None:
        """Queue new panoramas; a known one that is still queued gets the smaller depth."""
        with self.db:
            self.db.execute("BEGIN")
            self._enqueue(pano_ids, depth)

    def _enqueue(self, pano_ids: list[str], depth: int) -> None:
        for pid in pano_ids:
            self.db.execute(
                "INSERT INTO panos (pano_id, depth, status) VALUES (?, ?, ?) "
                "ON CONFLICT(pano_id) DO UPDATE SET depth = min(depth, excluded.depth) "
                "WHERE status = 'queued'", (pid, depth, QUEUED))

    def next_queued(self, exclude: set[str], limit: int,
                    below: tuple[int, str] | None = None) -> list[tuple[str, int]]:
        """Up to ``limit`` queued panoramas in BFS order, skipping ``exclude``."""
        sql = "SELECT pano_id, depth FROM panos WHERE status = 'queued'"
        args: list = []
        if below is not None:
            sql += " AND (depth < ? OR (depth = ? AND pano_id < ?))"
            args += [below[0], below[0], below[1]]
        sql += " ORDER BY depth, pano_id LIMIT ?"
        args.append(limit + len(exclude))
        rows = self.db.execute(sql, args).fetchall()
        return [(p, d) for p, d in rows if p not in exclude][:limit]

    def finish(self, pano_id: str, status: str, metadata: dict | None = None,
               files: list[str] | None = None, reason: str | None = None,
               expand: list[str] | None = None, depth: int = 0) -> None:
        """Record one panorama's outcome and queue its neighbours, in one transaction."""
        with self.db:
            self.db.execute("BEGIN")
            self.db.execute(
                "UPDATE panos SET status=?, reason=?, metadata=?, files=? WHERE pano_id=?",
                (status, reason, json.dumps(metadata) if metadata is not None else None,
                 json.dumps(files) if files is not None else None, pano_id))
            if expand:
                self._enqueue(expand, depth + 1)

    def counts(self) -> dict[str, int]:
        return dict(self.db.execute("SELECT status, count(*) FROM panos GROUP BY status"))

    def kth_done_key(self, k: int) -> tuple[int, str] | None:
        row = self.db.execute(
            "SELECT depth, pano_id FROM panos WHERE status='done' ORDER BY depth, pano_id "
            "LIMIT 1 OFFSET ?", (k - 1,)).fetchone()
        return (row[0], row[1]) if row else None

    def done_after(self, key: tuple[int, str]) -> list[tuple[str, list[str]]]:
        rows = self.db.execute(
            "SELECT pano_id, files FROM panos WHERE status='done' AND "
            "(depth > ? OR (depth = ? AND pano_id > ?))", (key[0], key[0], key[1])).fetchall()
        return [(p, json.loads(f or "[]")) for p, f in rows]

    def mark(self, pano_ids: list[str], status: str) -> None:
        with self.db:
            self.db.execute("BEGIN")
            self.db.executemany("UPDATE panos SET status=? WHERE pano_id=?",
                                [(status, p) for p in pano_ids])

    def rows(self, status: str) -> list[tuple[str, dict, list[str]]]:
        out = self.db.execute(
            "SELECT pano_id, metadata, files FROM panos WHERE status=? ORDER BY pano_id",
            (status,)).fetchall()
        return [(p, json.loads(m or "null"), json.loads(f or "[]")) for p, m, f in out]

    def failures(self) -> list[tuple[str, str]]:
        return self.db.execute(
            "SELECT pano_id, reason FROM panos WHERE status='failed' ORDER BY pano_id").fetchall()

    def close(self) -> None:
        self.db.close()
