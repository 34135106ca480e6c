"""The study runner the seed studies share (paper_table.py, history_study.py, robofactory.py).

A study is a plan of runs (train one policy, evaluate it), each run keyed. What every study needs of it:

- :class:`Record`: the finished runs in ``results/<name>_runs.json``, written atomically under a lock, so an
  interrupted command loses nothing and commands for other seeds may run side by side; a run being trained is
  claimed (:meth:`Record.running`), so two commands whose seeds overlap never train the same run twice.
- :class:`Partial`: one run's evaluations so far, in the work folder until the run is recorded, so a run cut
  off mid-evaluation keeps what it has.
- :func:`train_evaluating`: train to the run's steps, evaluating the EMA at evenly spaced checkpoints, resuming
  from the last evaluation (the trainer's checkpoint at that step) instead of from the start.
- :func:`run_plan` and :func:`print_left`: the loop over the runs not recorded yet, and the dry run's cost.
- :func:`paired`: the paired difference over seeds and Student's t at 95 %; :func:`cell`, :func:`mean_std`,
  :func:`binomial_se` for the tables.

Each study script keeps only its own settings, its runs and its tables.
"""
from __future__ import annotations

import contextlib
import fcntl
import json
import math
import re
import statistics
from pathlib import Path

from cdp.folders import write_json_atomic

# Two-sided 95 % critical values of Student's t by degrees of freedom: with 3 seeds a paired difference needs
# 4.3 standard errors.
T95 = {1: 12.71, 2: 4.30, 3: 3.18, 4: 2.78, 5: 2.57, 6: 2.45, 7: 2.36, 8: 2.31, 9: 2.26}


class Record:
    """A study's finished runs, ``key -> run``, in one JSON file.

    Every change is made to the record as it is on disk, under its lock (``flock`` on ``<file>.lock``), and
    written back atomically: a command for other seeds running beside this one never loses the runs another
    recorded after it started. ``rekey`` maps a stored run to its key (a study whose key format grew reads
    its older runs under the new keys).
    """

    def __init__(self, path: Path, rekey=None):
        self.path = Path(path)
        self.rekey = rekey

    def _read(self) -> dict:
        runs = json.loads(self.path.read_text()) if self.path.exists() else {}
        return {self.rekey(r): r for r in runs.values()} if self.rekey else runs

    def read(self) -> dict:
        with self.locked() as runs:
            return runs

    @contextlib.contextmanager
    def locked(self):
        """Hold the lock; yields the runs on disk."""
        self.path.parent.mkdir(parents=True, exist_ok=True)
        with open(self.path.with_name(self.path.name + ".lock"), "w") as lock:
            fcntl.flock(lock, fcntl.LOCK_EX)
            yield self._read()

    @contextlib.contextmanager
    def running(self, key: str):
        """Claim run ``key`` for this command while it trains: yields True, or False where another command holds
        it (two commands for overlapping seeds each train the runs the other is not training). The claim is an
        ``flock`` on ``<file>.running/<key>.lock``, so a command that dies lets go of its runs."""
        folder = self.path.with_name(self.path.name + ".running")
        folder.mkdir(parents=True, exist_ok=True)
        path = folder / (re.sub(r"[^A-Za-z0-9._-]", "_", key) + ".lock")
        with open(path, "w") as lock:
            try:
                fcntl.flock(lock, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except BlockingIOError:
                yield False
                return
            yield True
            # Only after a normal exit (the run recorded): a command that took the claim from here on finds the
            # run in the record, so removing the file the claim was on lets no second command train it.
            path.unlink(missing_ok=True)

    def add(self, key: str, run: dict) -> dict:
        """The record on disk with ``run`` added under ``key``, written back; returns the whole record."""
        with self.locked() as runs:
            runs[key] = run
            write_json_atomic(self.path, runs)
        return runs


class Partial:
    """One run's work so far (``data``, a dict), kept in ``path`` as each part ends, until the run is recorded."""

    def __init__(self, path: Path):
        self.path = Path(path)
        self.data = json.loads(self.path.read_text()) if self.path.exists() else {}

    def keep(self):
        self.path.parent.mkdir(parents=True, exist_ok=True)
        write_json_atomic(self.path, self.data)

    def done(self):
        self.path.unlink(missing_ok=True)


class TrainerFactory:
    """A run's trainer, fresh or resumed: ``build()`` makes the run's fresh policy, ``config`` is its
    ``TrainConfig``, and the trainer writes to ``folder``."""

    def __init__(self, build, data, config, folder: Path):
        self.build, self.data, self.config, self.folder = build, data, config, Path(folder)

    def __call__(self, resume: bool):
        from cdp.train import Trainer

        trainer = Trainer(self.build(), self.data, self.config, self.folder, progress=False, overwrite=not resume)
        return trainer.resume() if resume else trainer


def train_evaluating(factory: TrainerFactory, steps: int, n_evals: int, evaluate, partial: Partial):
    """Train to ``steps``, evaluating the EMA policy at ``steps * k // n_evals`` for k = 1 .. n_evals; returns
    ``(trainer, evaluations)``.

    Each evaluation (``evaluate(policy) -> dict``) is kept in ``partial.data["evals"]`` as it ends, and the
    trainer's checkpoint is written at each of those steps, so a command cut off mid-run continues from its
    last evaluation: the checkpoint is resumed (bitwise the training it cut off: ``Trainer.resume``) and the
    evaluations kept are not redone. A checkpoint at a step no kept evaluation explains (another budget's,
    or one whose evaluations were lost) starts the run over.
    """
    from cdp.policy import read_checkpoint

    at = [steps * k // n_evals for k in range(1, n_evals + 1)]
    evals = partial.data.setdefault("evals", [])
    k = len(evals)
    ckpt = factory.folder / "checkpoint.pt"
    # cut off while training the next segment (the checkpoint of the last evaluation), or while evaluating it
    resumable = {at[k - 1] if 0 < k <= n_evals else None, at[k] if k < n_evals else None} - {None}
    if ckpt.exists() and read_checkpoint(ckpt).get("step") in resumable:
        trainer = factory(resume=True)
    else:
        evals.clear()
        trainer = factory(resume=False)
    for k in range(len(evals), n_evals):
        if trainer.step < at[k]:
            trainer.fit(steps=at[k] - trainer.step)  # writes its checkpoint at the segment's end
        evals.append(evaluate(trainer.ema.model))
        partial.keep()
    return trainer, evals


def run_plan(plan, record: Record, key, run, said=lambda key, run: "", recorded=lambda q: None) -> dict:
    """Run each planned run ``q`` whose ``key(q)`` is not in the record yet (``run(q) -> dict``), adding each to
    the record as it ends, then ``recorded(q)`` (e.g. its :class:`Partial` done with). A run another command
    is training (:meth:`Record.running`) or has recorded meanwhile is left to it. Prints a line a run, with
    ``said(key, run)``; returns the record as it is on disk at the end."""
    for q in plan:
        with record.running(key(q)) as ours:
            if not ours:
                print(f"{key(q)}: another command is training it; left to that one", flush=True)
                continue
            if key(q) in record.read():
                continue
            runs = record.add(key(q), run(q))
            recorded(q)
        print(key(q), said(key(q), runs[key(q)]), flush=True)
    return record.read()


def print_left(command: str, left: int, total: int, hours: float):
    """The dry run's line: the runs left and what they would cost here."""
    print(f"{command}: {left} of {total} runs left, about {hours:.1f} h here (from the recorded runs' costs)")


def median_or(values, default: float) -> float:
    """The median of ``values`` (a cost recorded by earlier runs), or ``default`` where none is recorded."""
    values = list(values)
    return statistics.median(values) if values else default


def std(xs) -> float:
    return statistics.stdev(xs) if len(xs) > 1 else 0.0


def mean_std(xs) -> tuple[float, float]:
    return statistics.mean(xs), std(xs)


def binomial_se(p: float, n: int) -> float:
    """A success rate's binomial standard error, in points."""
    return 100 * math.sqrt(max(p * (1 - p), 1e-12) / max(n, 1))


def paired(a: dict, b: dict, names=("CDP", "DP")):
    """``a`` minus ``b`` in points over the seeds both have (``seed -> success`` in [0, 1]): ``(mean, standard
    error, seeds, seeds a is ahead in, verdict)``, or None under two seeds. A seed gives both methods the same
    demonstrations and evaluation episodes, so the difference is paired; it survives beyond Student's t at 95 %."""
    both = sorted(set(a) & set(b))
    if len(both) < 2:
        return None
    d = [100 * (a[s] - b[s]) for s in both]
    m, se = statistics.mean(d), std(d) / len(d) ** 0.5
    t = T95.get(len(d) - 1, 1.96)
    verdict = f"{names[0]} ahead" if m > t * se else f"{names[1]} ahead" if m < -t * se else "within the spread"
    return m, se, both, sum(x > 0 for x in d), verdict


def cell(xs: dict) -> str:
    """``seed -> success`` as ``mean ± std`` in points, ``-`` where there is none."""
    if not xs:
        return "-"
    v = [100 * x for x in xs.values()]
    return f"{statistics.mean(v):.0f}" + (f" ± {std(v):.0f}" if len(v) > 1 else "")
