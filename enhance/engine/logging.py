"""The run folder's logs: ``log.csv`` (one row per step), ``log.json`` (steps with the loss parts
and one summary per epoch) and the loss curve ``loss.png``."""

from __future__ import annotations

import csv
import io
import json
import warnings
from pathlib import Path

from runkit.atomicio import atomic_open, atomic_write_text, space_errors

PLOT_EVERY_S = 30.0  # log.json and the curve at most this often (and at the stop)


class Logger:
    """log.csv (appended per step) and log.json (rewritten at epoch ends and at the stop)."""

    COLUMNS = ("step", "epoch", "batch", "loss", "lr", "samples_per_s", "elapsed_s")

    def __init__(self, run_dir: Path, upto_step: int | None):
        self.csv_path = run_dir / "log.csv"
        self.json_path = run_dir / "log.json"
        self.steps: list[dict] = []
        self.epochs: list[dict] = []
        if upto_step is not None:
            self._read_history(upto_step)
        text = io.StringIO()
        w = csv.writer(text)
        w.writerow(self.COLUMNS)
        for r in self.steps:
            w.writerow([r[c] for c in self.COLUMNS])
        atomic_write_text(self.csv_path, text.getvalue())
        self._csv = open(self.csv_path, "a", newline="")  # noqa: SIM115
        self._writer = csv.writer(self._csv)

    def _read_history(self, upto_step: int) -> None:
        """A resumed run keeps the history up to its checkpoint's step (log.csv has every step,
        log.json the epoch summaries).  A damaged log (a partial last row of a killed run, a
        truncated log.json) loses only what is damaged, with a warning naming the file: the
        checkpoint, not the log, is what training resumes from."""
        problems = []
        if self.json_path.is_file():
            try:
                doc = json.loads(self.json_path.read_text())
                self.epochs = [e for e in doc.get("epochs", []) if e["last_step"] <= upto_step]
            except (ValueError, KeyError, TypeError, AttributeError) as e:
                problems.append(f"{self.json_path}: unreadable ({e}); its epoch summaries dropped")
        if self.csv_path.is_file():
            with open(self.csv_path, newline="", errors="replace") as f:
                for line, row in enumerate(csv.DictReader(f), start=2):
                    try:
                        r = {k: float(row[k]) for k in row if k is not None}
                        for k in ("step", "epoch", "batch"):
                            r[k] = int(r[k])
                        if None in row or set(self.COLUMNS) - set(r):
                            raise ValueError("wrong number of fields")
                    except (TypeError, ValueError, KeyError) as e:
                        problems.append(f"{self.csv_path}: line {line} damaged ({e}); dropped")
                        continue
                    if r["step"] <= upto_step:
                        self.steps.append(r)
        for message in problems:
            warnings.warn(
                f"{message}; the checkpoint is intact and training resumes from it",
                RuntimeWarning,
                stacklevel=3,
            )

    def step(self, row: dict) -> None:
        self.steps.append(row)
        with space_errors(self.csv_path):
            self._writer.writerow([row[c] for c in self.COLUMNS])
            self._csv.flush()

    def epoch(self, row: dict) -> None:
        self.epochs.append(row)

    def dump(self, extra: dict | None = None) -> None:
        doc = {"steps": self.steps, "epochs": self.epochs}
        doc.update(extra or {})
        atomic_write_text(self.json_path, json.dumps(doc) + "\n")

    def plot(self, path: Path, title: str) -> None:
        if not self.steps:
            return
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
        import numpy as np

        s = np.array([r["step"] for r in self.steps])
        loss = np.array([r["loss"] for r in self.steps])
        fig, ax = plt.subplots(figsize=(6, 3.6), dpi=110)
        ax.plot(s, loss, lw=0.7, alpha=0.5, label="step loss")
        if len(loss) >= 5:
            k = max(2, len(loss) // 20)
            sm = np.convolve(loss, np.ones(k) / k, mode="valid")
            ax.plot(s[k - 1 :], sm, lw=1.5, label=f"mean of {k} steps")
        if self.epochs:
            ax.plot(
                [e["last_step"] for e in self.epochs],
                [e["mean_loss"] for e in self.epochs],
                "o-",
                ms=3,
                label="epoch mean",
            )
        ax.set_xlabel("step")
        ax.set_ylabel("training loss")
        ax.set_title(title, fontsize=9)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7)
        fig.tight_layout()
        with atomic_open(path) as f:
            fig.savefig(f, format="png")
        plt.close(fig)

    def close(self) -> None:
        self._csv.close()


class NullLogger(Logger):
    """What ranks other than 0 log: nothing on disk (the steps are kept for the summary)."""

    def __init__(self):
        self.steps, self.epochs = [], []

    def step(self, row: dict) -> None:
        self.steps.append(row)

    def dump(self, extra: dict | None = None) -> None:
        pass

    def plot(self, path: Path, title: str) -> None:
        pass

    def close(self) -> None:
        pass
