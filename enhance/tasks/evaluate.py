"""Task metrics of a task network over a dataset, on the degraded or clean images, optionally
enhanced first: what ``enhance eval-task``, ``pretrain-task``'s evaluation, task-driven
validation and the paper's task tables score."""

from __future__ import annotations

import time

import torch
from torch import nn

from enhance.tasks.base import Task, batch_to, collate


@torch.no_grad()
def evaluate_task(
    task: Task,
    dataset,
    enhancer: nn.Module | None = None,
    input: str = "degraded",
    batch_size: int = 1,
    device: str | torch.device = "cpu",
    limit: int | None = None,
    keep_predictions: bool = False,
) -> dict:
    """Task metrics over ``dataset`` for ``input`` ('degraded' | 'clean'), optionally passed
    through ``enhancer`` first, by the call ``enhance eval`` makes per frame
    (:func:`enhance.evaluate.enhance_images`: padded by reflection to a multiple of 4,
    channels_last, cropped back, clamped to [0, 1]; give it ``enhance.evaluate.inference_form``
    of the net to run it as eval does, fused and streamed).  Streaming: per batch only the
    task's compact records are kept (``Task.records``).  Adds ``n``, ``seconds`` and, with
    ``keep_predictions``, the per-batch predictions and labels under ``_predictions`` /
    ``_labels``."""
    from enhance import evaluate

    device = torch.device(device)
    task.to(device).eval()
    if enhancer is not None:
        enhancer.to(device).eval()
    n = len(dataset) if limit is None else min(len(dataset), int(limit))
    records, preds, labels = [], [], []
    t0 = time.perf_counter()
    for start in range(0, n, batch_size):
        batch = collate([dataset[i] for i in range(start, min(n, start + batch_size))])
        if input not in batch:
            raise ValueError(f"the dataset has no {input!r} images")
        batch = batch_to(batch, device)
        x = batch[input]
        if enhancer is not None:  # the module attribute: one call for both commands
            x = evaluate.enhance_images(enhancer, x, device, channels_last=True).to(device)
        p = task.predict(task(x), batch)
        lab = batch_to(task.labels_only(batch), "cpu")
        records += task.batch_records(p, lab)
        if keep_predictions:
            preds.append(p)
            labels.append(lab)
    res = task.reduce(records)
    res.update(n=n, seconds=round(time.perf_counter() - t0, 3))
    if keep_predictions:
        res["_predictions"], res["_labels"] = preds, labels
    return res
