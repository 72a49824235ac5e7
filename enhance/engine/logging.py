"""The run folder's logs: ``log.csv`` (one row per step), ``log.json`` (steps with the loss parts
and one summary per epoch) and the loss curve ``loss.png``."""

from __future__ import annotations

import csv
import json
from pathlib import Path

from weathergen.atomicio import atomic_open, atomic_write_text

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
            # a resumed run keeps the history up to its checkpoint (log.csv has every step)
            if self.json_path.is_file():
                doc = json.loads(self.json_path.read_text())
                self.epochs = [e for e in doc.get("epochs", []) if e["last_step"] <= upto_step]
            if self.csv_path.is_file():
                with open(self.csv_path) as f:
                    for row in csv.DictReader(f):
                        r = {k: float(v) for k, v in row.items()}
                        for k in ("step", "epoch", "batch"):
                            r[k] = int(r[k])
                        if r["step"] <= upto_step:
                            self.steps.append(r)
        with open(self.csv_path, "w", newline="") as f:
            w = csv.writer(f)
            w.writerow(self.COLUMNS)
            for r in self.steps:
                w.writerow([r[c] for c in self.COLUMNS])
        self._csv = open(self.csv_path, "a", newline="")  # noqa: SIM115
        self._writer = csv.writer(self._csv)

    def step(self, row: dict) -> None:
        self.steps.append(row)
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
