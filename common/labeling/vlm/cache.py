"""Persistent label cache: the same query is never paid for twice, across runs and restarts.

Key: SHA-256 over the content hashes of Image 1 and Image 2 (in that order — swapping them is
another query), the goal text, the prompt template's digest and the model id. Sampling settings
are not part of the key: a cached answer is reused whatever the temperature.

Every row keeps the full VLM answer next to its label, so a user can read why it was given::

    sqlite3 runs/labeler-cache.sqlite \\
      "select label, parsed, substr(answer, -300) from labels where goal like 'Open%' limit 5"

Answers that held no label are stored too (they were paid for); pairs the backend could not
answer at all (HTTP errors, a failed generate) are not, so they are asked again next time.
An empty ``labeler.cache_path`` keeps the cache in memory only (lost at exit).
"""

from __future__ import annotations

import hashlib
import json
import logging
import sqlite3
import threading
import time
from pathlib import Path

from common.labeling.backend import Labels, PairBatch
from common.labeling.vlm.base import BackendUnavailable, take
from common.labeling.vlm.images import image_hash

log = logging.getLogger("labeler.cache")

_SCHEMA = """
CREATE TABLE IF NOT EXISTS labels (
    key TEXT PRIMARY KEY,
    image1 TEXT NOT NULL,          -- content hash of Image 1
    image2 TEXT NOT NULL,          -- content hash of Image 2
    goal TEXT NOT NULL,
    prompt TEXT NOT NULL,          -- template digest (see table prompts)
    model TEXT NOT NULL,
    label INTEGER,                 -- 0, 1, -1; NULL: the answer held no label
    answer TEXT NOT NULL,          -- the full VLM answer
    task TEXT, run TEXT, backend TEXT,
    created REAL NOT NULL
);
CREATE TABLE IF NOT EXISTS prompts (
    digest TEXT PRIMARY KEY, name TEXT, system TEXT, user TEXT
);
"""


def cache_key(h1: str, h2: str, goal: str, prompt_digest: str, model: str) -> str:
    return hashlib.sha256(json.dumps([h1, h2, goal, prompt_digest, model]).encode()).hexdigest()


class LabelCache:
    """SQLite (WAL) store of answered pairs; thread-safe; ``path=""`` is in memory."""

    def __init__(self, path: str | Path = ""):
        self.path = str(path)
        if self.path:
            Path(self.path).expanduser().parent.mkdir(parents=True, exist_ok=True)
        self._db = sqlite3.connect(str(Path(self.path).expanduser()) if self.path else ":memory:",
                                   check_same_thread=False, timeout=30)
        self._lock = threading.Lock()
        with self._lock:
            if self.path:
                self._db.execute("PRAGMA journal_mode=WAL")
                self._db.execute("PRAGMA synchronous=NORMAL")   # WAL: still never corrupt; no fsync per batch
            self._db.executescript(_SCHEMA)
            self._db.commit()

    def get_many(self, keys: list[str]) -> dict[str, tuple[int | None, str]]:
        """{key: (label or None, answer)} for the keys present."""
        out: dict[str, tuple[int | None, str]] = {}
        uniq = list(dict.fromkeys(keys))
        with self._lock:
            for i in range(0, len(uniq), 500):
                part = uniq[i:i + 500]
                marks = ",".join("?" * len(part))
                rows = self._db.execute(f"SELECT key, label, answer FROM labels WHERE key IN ({marks})", part).fetchall()
                out.update({k: (lab, ans) for k, lab, ans in rows})
        return out

    def put_many(self, rows: list[dict]) -> None:
        if not rows:
            return
        now = time.time()
        with self._lock:
            self._db.executemany(
                "INSERT OR REPLACE INTO labels (key, image1, image2, goal, prompt, model, label, answer, task, run, "
                "backend, created) VALUES (:key, :image1, :image2, :goal, :prompt, :model, :label, :answer, :task, "
                ":run, :backend, :created)", [{"created": now, **r} for r in rows])
            self._db.commit()

    def put_prompt(self, digest: str, name: str, system: str | None, user: str) -> None:
        with self._lock:
            self._db.execute("INSERT OR IGNORE INTO prompts (digest, name, system, user) VALUES (?, ?, ?, ?)",
                             (digest, name, system, user))
            self._db.commit()

    def __len__(self) -> int:
        with self._lock:
            return int(self._db.execute("SELECT COUNT(*) FROM labels").fetchone()[0])

    def close(self) -> None:
        with self._lock:
            self._db.close()


class CachedBackend:
    """A VLM backend behind the cache: cached pairs never reach it; a pair asked twice in one
    batch is asked once."""

    uses_truth = False

    def __init__(self, inner, cache: LabelCache):
        self.inner = inner
        self.cache = cache
        self.name = inner.name
        self._prompts_seen: set[str] = set()

    def label(self, batch: PairBatch) -> Labels:
        n = len(batch.goal)
        keys, meta = [], []
        for i in range(n):
            goal, digest, model = self.inner.cache_identity(batch, i)
            h1, h2 = image_hash(batch.images0[i]), image_hash(batch.images1[i])
            keys.append(cache_key(h1, h2, goal, digest, model))
            meta.append(dict(image1=h1, image2=h2, goal=goal, prompt=digest, model=model,
                             task=batch.task[i] if batch.task else "", run=batch.run[i] if batch.run else "",
                             backend=self.inner.name))
            if digest not in self._prompts_seen:
                t = self.inner.prompts.template_for(meta[-1]["task"])
                self.cache.put_prompt(digest, t.name, t.system, t.user)
                self._prompts_seen.add(digest)
        hits = self.cache.get_many(keys)
        first: dict[str, int] = {}
        for i, k in enumerate(keys):
            if k not in hits and k not in first:
                first[k] = i
        fresh: dict[str, tuple[int, str, bool, bool]] = {}   # key -> (label, answer, parsed, failed)
        if first:
            idx = list(first.values())
            try:
                got = self.inner.label(take(batch, idx), [(meta[i]["image1"], meta[i]["image2"]) for i in idx])
            except BackendUnavailable as e:
                if not hits:
                    raise           # nothing to answer with: the labeler replies an error, the trainer retries
                log.warning("%s; answering the %d cached pairs, the rest as no label", e, len(hits))
                got = Labels([-1] * len(idx), [f"[no answer: {e}]"] * len(idx), parsed=[False] * len(idx),
                             failed=[True] * len(idx))
            rows = []
            for j, i in enumerate(idx):
                failed = bool(got.failed[j]) if got.failed else False
                parsed = bool(got.parsed[j]) if got.parsed else True
                fresh[keys[i]] = (got.labels[j], got.answers[j], parsed, failed)
                if not failed:
                    rows.append({**meta[i], "key": keys[i], "label": got.labels[j] if parsed else None,
                                 "answer": got.answers[j]})
            self.cache.put_many(rows)
        out = Labels([], [], parsed=[], cached=[], failed=[])
        for i, k in enumerate(keys):
            if k in hits:
                label, answer = hits[k]
                out.labels.append(-1 if label is None else int(label))
                out.answers.append(answer)
                out.parsed.append(label is not None)
                out.cached.append(True)
                out.failed.append(False)
            else:
                label, answer, parsed, failed = fresh[k]
                out.labels.append(label)
                out.answers.append(answer)
                out.parsed.append(parsed)
                out.cached.append(first[k] != i)      # a repeat within this batch was not asked again
                out.failed.append(failed)
        if hits:
            log.debug("%d of %d pairs from the cache", sum(out.cached), n)
        return out

    def close(self) -> None:
        self.inner.close()
        self.cache.close()
