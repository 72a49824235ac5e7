"""Mutation check: break the code in known, plausible ways and see whether the tests notice.

Each :class:`Mutation` is one textual replacement in one file (the old text must occur exactly
once, or the script stops: the list has to follow the code) and the tests that should catch it.
The script copies the tracked and untracked-but-not-ignored files of the working tree into a
scratch folder, checks that the listed tests pass there unmutated, then for each mutation applies
it, runs its tests (one process, ``-x``, a timeout), restores the file, and prints a Markdown
table: killed (a test failed), survived (all passed), timeout, or error (pytest could not run
them, e.g. a listed test is missing).  Exit status 1 if any mutation survived or errored.

    python benchmarks/mutate.py                 # all of them (~15 min on one core)
    python benchmarks/mutate.py --only drops,onnx --timeout 300
    python benchmarks/mutate.py --list
"""

from __future__ import annotations

import argparse
import os
import shutil
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]


@dataclass(frozen=True)
class Mutation:
    """Replace ``old`` (exactly once in ``file``) by ``new``; ``tests`` should then fail."""

    name: str
    file: str
    old: str
    new: str
    tests: tuple[str, ...]


COMPOSE = "weathergen/effects/compose.py"
DROPS = "weathergen/effects/drops.py"
T_COMPOSE = "tests/test_compose.py"
T_DROPS = "tests/test_drops.py"
T_OPTICS = "tests/test_optics.py"
T_EQUIV_DROPS = (
    "tests/test_speed_equivalence.py::"
    "test_drops_applied_per_region_are_bit_identical_to_the_whole_frame"
)
T_SIGINT = "tests/test_engine.py::test_sigint_at_any_point_of_a_step_resumes_exactly"
T_RESUME = "tests/test_train.py::test_resume_equals_uninterrupted"
T_ENGINE = "tests/test_engine.py"
STREAM = "enhance/inference/stream.py"
T_STREAM = "tests/test_stream.py"
T_GBN = "tests/test_ddp.py::test_global_batchnorm_equals_batchnorm_over_the_whole_batch"
T_DEPTH = "tests/test_depth.py"
INFERPLAN = "enhance/inference/plan.py"
MEMPLAN = "enhance/engine/memplan.py"
T_MEMPLAN = "tests/test_memplan.py"
T_INFERPLAN = "tests/test_inferplan.py"
T_MODELS = "tests/test_models.py"
T_LOSSES = ("tests/test_train.py::test_losses_against_formulas_on_tiny_tensors",)
T_AUGMENT = "tests/test_augment.py::test_crop_and_flips_move_every_label_with_the_content_it_marks"

MUTATIONS: list[Mutation] = [
    Mutation(
        "streaks never composited",
        COMPOSE,
        "            img = composite_streaks(img, alpha3, airlight)\n",
        "            img = img\n",
        (T_COMPOSE, "tests/test_sampling.py"),
    ),
    Mutation(
        "haze on z-depth, not ray distance",
        COMPOSE,
        "img = haze(self.image, self.haze_distance, beta, airlight)",
        "img = haze(self.image, self.haze_distance / self.camera.ray_length_factor(), beta, "
        "airlight)",
        (T_COMPOSE, "tests/test_sampling.py"),
    ),
    Mutation(
        "guided-filter refinement dropped",
        COMPOSE,
        "refined_distance(clean, self.distance) if refine_haze else self.distance",
        "self.distance",
        (T_COMPOSE, "tests/test_sampling.py"),
    ),
    Mutation(
        "no Snell refraction glass -> water",
        DROPS,
        "d_w, _ = _refract(d, nn, 1.0 / N_WATER)",
        "d_w = d",
        (T_DROPS,),
    ),
    Mutation(
        "sphere centre on the wrong side of the glass",
        DROPS,
        "sphere_c = centres[drop] - (radius * np.cos(tau))[:, None] * n",
        "sphere_c = centres[drop] + (radius * np.cos(tau))[:, None] * n",
        (T_DROPS,),
    ),
    Mutation(
        "no meniscus term",
        DROPS,
        "shade = t_in * t_out * (1.0 - rim_darkening * meniscus**2)",
        "shade = t_in * t_out",
        (T_DROPS,),
    ),
    Mutation(
        "ONNX check compares PyTorch with itself",
        "enhance/inference/export.py",
        'lambda x: sess.run(["enhanced"], {"degraded": x.numpy()})[0]',
        "lambda x: model(x).detach()",
        ("tests/test_export.py",),
    ),
    Mutation(
        "OpenVINO check never runs the IR",
        "enhance/inference/export.py",
        "return np.array(request.infer({0: x.numpy()})[0], copy=True)",
        "return model(x).detach()",
        ("tests/test_export.py",),
    ),
    Mutation(
        "OpenVINO IR saved with float16 weights",
        "enhance/inference/export.py",
        "ov.save_model(converted, str(tmp_xml), compress_to_fp16=False)",
        "ov.save_model(converted, str(tmp_xml), compress_to_fp16=True)",
        ("tests/test_export.py",),
    ),
    Mutation(
        "RNG state not restored on resume",
        "enhance/engine/loop.py",
        'set_rng_state(ckpt["rng"])',
        'ckpt["rng"]',
        (T_SIGINT, T_RESUME),
    ),
    Mutation(
        "haze t <-> 1 - t",
        "weathergen/effects/haze.py",
        "return toward(j, cv_scalar(airlight), expand3(t))",
        "return toward(j, cv_scalar(airlight), expand3(1.0 - t))",
        ("tests/test_haze.py", T_COMPOSE),
    ),
    Mutation(
        "no Snell refraction water -> air",
        DROPS,
        "d_a, tir = _refract(d_w, m, N_WATER)",
        "d_a, tir = d_w, np.zeros(len(d_w), bool)",
        (T_DROPS,),
    ),
    Mutation(
        "drops not inverted (upright view)",
        DROPS,
        "my = np.where(lost, pv, camera.fy * hit[:, 1] / hz + camera.cy)",
        "my = np.where(lost, pv, 2 * pv - (camera.fy * hit[:, 1] / hz + camera.cy))",
        (T_DROPS,),
    ),
    Mutation(
        "SSIM window 7 instead of 11",
        "enhance/metrics.py",
        "win_size=11, win_sigma=1.5)",
        "win_size=7, win_sigma=1.5)",
        ("tests/test_metrics.py",),
    ),
    Mutation(
        "SSIM sigma 1.0 instead of 1.5",
        "enhance/metrics.py",
        "win_size=11, win_sigma=1.5)",
        "win_size=11, win_sigma=1.0)",
        ("tests/test_metrics.py",),
    ),
    Mutation(
        "TuSimple threshold without / cos(angle)",
        "enhance/tasks/lane.py",
        "threshs = [pixel_thresh / np.cos(angle) for angle in angles]",
        "threshs = [pixel_thresh for angle in angles]",
        ("tests/test_lane_metric.py",),
    ),
    Mutation(
        "drop boxes not grown by the defocus's reach",
        "weathergen/effects/sparse_blur.py",
        "return int(np.ceil(4.0 * sigma)) + 2",
        "return 2",
        (T_EQUIV_DROPS,),
    ),
    Mutation(
        "drop box on the frame's right edge not aligned (OpenCV's scalar tail)",
        "weathergen/effects/sparse_blur.py",
        "(y0, y1, x0 if x1 < w else x0 // EDGE_ALIGN_PX * EDGE_ALIGN_PX, x1)",
        "(y0, y1, x0, x1)",
        (T_EQUIV_DROPS,),
    ),
    Mutation(
        "drop boxes' odd-frame half-resolution fallback dropped",
        DROPS,
        "    if sigma >= 3.0 and (h % 2 or w % 2):",
        "    if False:",
        (T_EQUIV_DROPS,),
    ),
    Mutation(
        "streak samples of one rain draw reused for the other",
        COMPOSE,
        "            if p not in self._streaks:",
        "            if not self._streaks:",
        (T_COMPOSE, "tests/test_sampling.py", T_OPTICS),
    ),
    Mutation(
        "streak coverage x 0.1",
        "weathergen/effects/rain.py",
        "mass = (np.pi / 4 * width * width / n_s).astype(np.float32)",
        "mass = (0.1 * np.pi / 4 * width * width / n_s).astype(np.float32)",
        ("tests/test_rain.py", T_COMPOSE),
    ),
    Mutation(
        "renderer writes a variant's drops into the frame's shared float image",
        COMPOSE,
        "        own = img is not self.image  # this variant's own buffer",
        "        own = True  # this variant's own buffer",
        ("tests/test_speed_equivalence.py::test_renderer_overwrites_only_a_variants_own_buffer",),
    ),
    Mutation(
        "streaks of the finer blur classes splatted again with each coarser class",
        "weathergen/effects/rain.py",
        "        sel = sample_class == c",
        "        sel = sample_class >= c",
        (
            "tests/test_speed_equivalence.py::"
            "test_streaks_splatted_class_by_class_are_bit_identical_to_one_bincount",
        ),
    ),
    Mutation(
        "linear-light power off by 1e-4 of its exponent",
        "weathergen/effects/util.py",
        "    x *= np.float32(p)",
        "    x *= np.float32(p * 1.0001)",
        ("tests/test_speed_equivalence.py::test_srgb_conversions_are_within_cv2_pows_error",),
    ),
    Mutation(
        "GlobalBatchNorm backward without the mean terms",
        "enhance/engine/ddp.py",
        "c = -wi * sums[0] - a * mean.double()",
        "c = torch.zeros_like(a)",
        (T_GBN, "tests/test_ddp.py"),
    ),
    Mutation(
        "GlobalBatchNorm forward without the all-reduce",
        "enhance/engine/ddp.py",
        "sums = _sum_over_ranks(torch.stack([n, n * mean, n * (var + mean * mean)]), group)",
        "sums = torch.stack([n, n * mean, n * (var + mean * mean)])",
        (T_GBN, "tests/test_ddp.py"),
    ),
    Mutation(
        "GlobalBatchNorm backward without the all-reduce",
        "enhance/engine/ddp.py",
        "sums = _sum_over_ranks(torch.stack([gb, gw]).double(), ctx.group) / ctx.total",
        "sums = torch.stack([gb, gw]).double() / ctx.total",
        (T_GBN, "tests/test_ddp.py"),
    ),
    Mutation(
        "network fed zeros",
        "enhance/objectives.py",
        "out = self.enhancer.forward_features(degraded)\n        return self.loss_fn(",
        "out = self.enhancer.forward_features(torch.zeros_like(degraded))\n"
        "        return self.loss_fn(",
        ("tests/test_train.py",),
    ),
    # (the ONNX exporters evaluate BatchNorm with its running statistics whatever the module's
    # mode, so a train-mode ONNX export is no change; a TorchScript trace is one)
    Mutation(
        "export in train mode (TorchScript trace)",
        "enhance/inference/export.py",
        "torch.jit.trace(ImageOnly(model).eval(), x, check_trace=False)",
        "torch.jit.trace(ImageOnly(model).train(), x, check_trace=False)",
        ("tests/test_export.py",),
    ),
    Mutation(
        "optimizer state not restored on resume",
        "enhance/engine/loop.py",
        'opt.load_state_dict(ckpt["optimizer"])',
        'ckpt["optimizer"]',
        (T_SIGINT, T_RESUME),
    ),
    Mutation(
        "epoch position not restored on resume",
        "enhance/engine/loop.py",
        '                pos[k] = ckpt.get(k, pos[k]) if k == "best_step" else ckpt[k]'
        "  # older runs: none\n",
        '                pos[k] = pos[k] if k in ("epoch", "batch_in_epoch") else '
        'ckpt.get(k, pos[k]) if k == "best_step" else ckpt[k]\n',
        (T_SIGINT, T_RESUME),
    ),  # beyond the 22: the engine options that had no test
    Mutation(
        "grad_clip ignored",
        "enhance/engine/loop.py",
        "nn.utils.clip_grad_norm_(params, cfg.grad_clip)",
        'nn.utils.clip_grad_norm_(params, float("inf"))',
        (f"{T_ENGINE}::test_grad_clip_bounds_the_gradient_norm_each_step",),
    ),
    Mutation(
        "max_time ignored",
        "enhance/engine/loop.py",
        "timed_out = cfg.max_time is not None and now - self.t_start >= cfg.max_time",
        "timed_out = False",
        (f"{T_ENGINE}::test_max_time_stops_after_the_step_that_reaches_it_and_resumes",),
    ),
    Mutation(
        "--amp ignored (autocast never enabled)",
        "enhance/engine/runtime.py",
        "enabled=self.amp_dtype is not None,",
        "enabled=False,",
        (f"{T_ENGINE}::test_amp_bf16_runs_the_forward_in_bfloat16",),
    ),
    Mutation(
        "streamed conv halo: edge rows repeated instead of zero padding",
        STREAM,
        "pieces.insert(at, pieces[0].new_zeros(shape).contiguous(memory_format=fmt))",
        "pieces.insert(at, pieces[0][:, :, :1].expand(shape).contiguous(memory_format=fmt))",
        (T_STREAM,),
    ),
    Mutation(
        "streamed lag ignores the conv's padding",
        STREAM,
        "n.lag = max((i.lag for i in inputs), default=0) + radius",
        "n.lag = max((i.lag for i in inputs), default=0)",
        (T_STREAM,),
    ),
    Mutation(
        "line buffer drops the halo rows a consumer still reads",
        STREAM,
        "keep = min((u.hi - u.radius for u in self.users), default=self.hi)",
        "keep = min((u.hi for u in self.users), default=self.hi)",
        (T_STREAM,),
    ),
    Mutation(
        "streamed forward leaves its node graph to the garbage collector",
        STREAM,
        "                n.users.clear()\n                n.inputs.clear()\n",
        "",
        (T_STREAM,),
    ),
    Mutation(
        "training ignores SIGTERM (killed without saving)",
        "enhance/engine/loop.py",
        "    SIGNALS = (signal.SIGINT, signal.SIGTERM)",
        "    SIGNALS = (signal.SIGINT,)",
        ("tests/test_engine.py::test_real_signal_saves_the_finished_step_and_resumes_exactly",),
    ),
    Mutation(
        "DDP launcher keeps SIGTERM to itself",
        "enhance/engine/launch.py",
        "                        os.kill(proc.pid, signum)",
        "                        pass",
        (
            "tests/test_engine.py::test_sigterm_to_the_ddp_launcher_stops_every_rank_at_a_saved_step",
        ),
    ),
    Mutation(
        "side-by-side worker keeps the parent's SIGTERM handler (terminate() deadlocks)",
        "paper/runner.py",
        "    signal.signal(signal.SIGTERM, signal.SIG_DFL)\n",
        "",
        (
            "tests/test_runner.py::test_a_forked_worker_dies_on_terminate_not_by_the_parents_handler",
        ),
    ),
    Mutation(
        "SIGTERM handler never installed (synth's pool left writing into a dead pipe)",
        "runkit/interrupt.py",
        "    previous = signal.signal(signal.SIGTERM, raise_)",
        "    previous = signal.getsignal(signal.SIGTERM)",
        ("tests/test_interrupt.py",),
    ),
    # issue 27: an independent set of plausible single-line bugs the suite let through, and
    # others like them in the code they sit in
    Mutation(
        "eval PSNR against the degraded image, not the clean one",
        "enhance/evaluate.py",
        "p, s = float(psnr(o8, c8)[0]), float(ssim(o8, c8)[0])",
        "p, s = float(psnr(o8, d8)[0]), float(ssim(o8, c8)[0])",
        ("tests/test_metrics.py::test_evaluate_scores_against_skimage",),
    ),
    Mutation(
        "eval leaves the model in eval mode",
        "enhance/evaluate.py",
        "    model.train(was_training)\n",
        "",
        ("tests/test_metrics.py::test_evaluate_leaves_a_training_model_in_training_mode",),
    ),
    Mutation(
        "training not put back in training mode after validation",
        "enhance/engine/loop.py",
        "        row = validate.fn(self.net, self.rt)\n        self.objective.train()\n",
        "        row = validate.fn(self.net, self.rt)\n",
        (f"{T_ENGINE}::test_training_mode_is_restored_after_each_validation",),
    ),
    Mutation(
        "sky: a detached patch below mid-height kept",
        "weathergen/depth/sky.py",
        "detached_ok = (area >= 0.25 * min_area * h * w) & (lower == 0)",
        "detached_ok = area >= 0.25 * min_area * h * w",
        ("tests/test_depth.py::test_sky_mask_keeps_a_detached_patch_only_in_the_upper_half",),
    ),
    Mutation(
        "depth above the top beam filled from the nearest pixel, not carried up the column",
        "weathergen/depth/lidar.py",
        "fill = todo & above",
        "fill = todo & ~above",
        (f"{T_DEPTH}::test_extrapolate_up_carries_each_column_up_not_the_nearest_pixel",),
    ),
    Mutation(
        "LiDAR raster: column scaled by the height ratio",
        "weathergen/depth/lidar.py",
        "col = np.floor((u + 0.5) * (out_w / w)).astype(np.int64)",
        "col = np.floor((u + 0.5) * (out_h / h)).astype(np.int64)",
        (f"{T_DEPTH}::test_projection_lands_on_expected_pixel",),
    ),
    Mutation(
        "Fresnel: sum of the two reflectances instead of their mean",
        DROPS,
        "1.0 - 0.5 * (rs + rp))",
        "1.0 - (rs + rp))",
        (f"{T_DROPS}::test_drop_shade_is_the_fresnel_transmittance_of_both_surfaces",),
    ),
    Mutation(
        "merge keeps a same-size destination shard without checking its SHA-256",
        "weathergen/shards.py",
        '            and sha256_file(dst) == e["sha256"]\n',
        "",
        (
            "tests/test_distributed.py::"
            "test_a_second_merge_replaces_a_destination_shard_damaged_in_place",
        ),
    ),
    Mutation(
        "manifest written in place (torn by a failure halfway)",
        "weathergen/shards.py",
        "    path = directory / MANIFEST\n"
        '    atomic_write_text(path, json.dumps(doc, indent=1, sort_keys=True) + "\\n")',
        "    path = directory / MANIFEST\n"
        "    with space_errors(path):\n"
        '        path.write_text(json.dumps(doc, indent=1, sort_keys=True) + "\\n")',
        ("tests/test_faults.py::test_a_manifest_write_that_fails_halfway_leaves_the_old_manifest",),
    ),
    Mutation(
        "stale lock record not truncated on takeover",
        "runkit/runlock.py",
        "        f.truncate(0)\n        if exclusive:",
        "        if exclusive:",
        (
            "tests/test_faults.py::"
            "test_after_taking_over_a_stale_lock_the_refusal_names_the_new_holder",
        ),
    ),
    Mutation(
        "ONNX check runs only the first size (dynamic axes unchecked)",
        "enhance/inference/export.py",
        '    sess = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])\n'
        "    g = torch.Generator().manual_seed(seed)\n"
        "    inputs = [torch.rand(1, 3, h, w, generator=g) for w, h in "
        "_sizes(size)[: 2 if dynamic else 1]]",
        '    sess = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])\n'
        "    g = torch.Generator().manual_seed(seed)\n"
        "    inputs = [torch.rand(1, 3, h, w, generator=g) for w, h in _sizes(size)[:1]]",
        ("tests/test_export.py::test_a_fixed_size_file_fails_the_dynamic_check",),
    ),
    Mutation(
        "OpenVINO check runs only the first size (dynamic shape unchecked)",
        "enhance/inference/export.py",
        "    request = compiled.create_infer_request()\n"
        "    g = torch.Generator().manual_seed(seed)\n"
        "    inputs = [torch.rand(1, 3, h, w, generator=g) for w, h in "
        "_sizes(size)[: 2 if dynamic else 1]]",
        "    request = compiled.create_infer_request()\n"
        "    g = torch.Generator().manual_seed(seed)\n"
        "    inputs = [torch.rand(1, 3, h, w, generator=g) for w, h in _sizes(size)[:1]]",
        ("tests/test_export.py::test_a_fixed_size_ir_fails_the_dynamic_openvino_check",),
    ),
    Mutation(
        "task-driven beta default 0.1",
        "enhance/engine/config.py",
        "DEFAULT_BETA = 0.01",
        "DEFAULT_BETA = 0.1",
        (
            "tests/test_fie.py::test_gradients_reach_enhancer_and_fie_not_task",
            "tests/test_taskdriven_train.py::test_train_task_depth_checkpoint_eval_resume",
        ),
    ),
    Mutation(
        "lane FN forgiven with more than 4 gt lanes even when none was missed",
        "enhance/tasks/lane.py",
        "    if len(gt) > 4 and fn > 0:\n",
        "    if len(gt) > 4:\n",
        ("tests/test_lane_metric.py::test_more_than_four_gt_lanes_drop_the_worst",),
    ),
    Mutation(
        "RESCAN loss: stage MSEs averaged, not summed",
        "enhance/losses.py",
        "    loss = torch.stack(terms).sum()",
        "    loss = torch.stack(terms).mean()",
        T_LOSSES,
    ),
    Mutation(
        "-SSIM loss with data range 255 on [0, 1] images",
        "enhance/losses.py",
        "    return -ssim(pred.float(), target.float(), data_range=1.0, size_average=True)",
        "    return -ssim(pred.float(), target.float(), data_range=255.0, size_average=True)",
        T_LOSSES,
    ),
    Mutation(
        "stage-wise Charbonnier on the last stage only",
        "enhance/losses.py",
        "    loss = torch.stack(terms).mean()",
        "    loss = terms[-1]",
        T_LOSSES,
    ),
    Mutation(
        "DeRaindrop attention weights 0.8^t (first map weighted most)",
        "enhance/losses.py",
        "DERAINDROP_THETA ** (n - 1 - t)",
        "DERAINDROP_THETA**t",
        T_LOSSES,
    ),
    Mutation(
        "ours: output conv not zero-initialised (untrained net not the identity)",
        "enhance/models/ours.py",
        'zero_head=self.residual != "none",',
        "zero_head=False,",
        (f"{T_MODELS}::test_untrained_ours_is_exactly_the_identity",),
    ),
    Mutation(
        "ours: residual forms swapped (previous <-> input)",
        "enhance/models/ours.py",
        'x = {"input": bad, "previous": x, "none": 0}[self.residual] + y',
        'x = {"input": x, "previous": bad, "none": 0}[self.residual] + y',
        (f"{T_MODELS}::test_ours_output_form_with_a_constant_head",),
    ),
    Mutation(
        "ours: head_scale never applied",
        "enhance/models/ours.py",
        "return (y if self.head_scale == 1.0 else y * self.head_scale), h",
        "return y, h",
        (f"{T_MODELS}::test_ours_output_form_with_a_constant_head",),
    ),
    Mutation(
        "PReNet LSTM forgets its cell state",
        "enhance/models/prenet.py",
        "            c = gf * c + gi * gg",
        "            c = gi * gg",
        (f"{T_MODELS}::test_prenet_lstm_and_skip_by_hand",),
    ),
    Mutation(
        "PReNet without the input skip",
        "enhance/models/prenet.py",
        "            x = self.conv(x) + inp",
        "            x = self.conv(x)",
        (f"{T_MODELS}::test_prenet_lstm_and_skip_by_hand",),
    ),
    Mutation(
        "RESCAN rain layers not accumulated over the stages",
        "enhance/models/rescan.py",
        "                r = r + prev",
        "                r = r + 0 * prev",
        (f"{T_MODELS}::test_rescan_accumulates_the_rain_layers_by_hand",),
    ),
    Mutation(
        "DeRaindrop attention LSTM forgets its cell state",
        "enhance/models/deraindrop.py",
        "            c = gf * c + gi * gg",
        "            c = gi * gg",
        (f"{T_MODELS}::test_deraindrop_attention_maps_by_hand",),
    ),
    # the inference memory plan (enhance/inference/plan.py, the newest code): survivors of the
    # existing tests, each killed by a test added for it
    Mutation(
        "inference plan: window not clipped to the frame",
        INFERPLAN,
        "tw, th = min(width, side), min(height, side)",
        "tw, th = side, side",
        (f"{T_INFERPLAN}::test_a_wide_short_frame_is_tiled_in_windows_clipped_to_the_frame",),
    ),
    Mutation(
        "inference plan: tiles tried only below the frame's shorter side",
        INFERPLAN,
        "peak.min_tile <= t < max(width, height)",
        "peak.min_tile <= t < min(width, height)",
        (f"{T_INFERPLAN}::test_a_wide_short_frame_is_tiled_in_windows_clipped_to_the_frame",),
    ),
    Mutation(
        "inference plan: one plan per frame size whatever the tile and overlap",
        INFERPLAN,
        "key = (width, height, tile, overlap)",
        "key = (width, height, 0, 0)",
        (f"{T_INFERPLAN}::test_the_planner_keeps_one_plan_per_size_tile_and_overlap",),
    ),
    Mutation(
        "inference probe: whole-frame bytes per pixel below the frame's own copies",
        INFERPLAN,
        "per_px = max(max(p2 - p1, 0.0) / (w2 * h2 - w1 * h1), frame_per_px)",
        "per_px = max(p2 - p1, 0.0) / (w2 * h2 - w1 * h1)",
        (f"{T_INFERPLAN}::test_the_probe_fits_its_model_to_the_measured_peaks",),
    ),
    Mutation(
        "inference probe: streamed per-column bytes include the frame's copies",
        INFERPLAN,
        "per_column = max(p2 - p1 - per_px * (w2 * h2 - w1 * h1), 0.0) / (w2 - w1)",
        "per_column = max(p2 - p1, 0.0) / (w2 - w1)",
        (f"{T_INFERPLAN}::test_the_probe_fits_its_model_to_the_measured_peaks",),
    ),
    # the step's memory check of pretrain-task and the eval inference form (recent commits)
    Mutation(
        "memory probe leaves the module in training mode",
        MEMPLAN,
        "        module.train(training)\n\n\ndef _base_bytes",
        "        pass\n\n\ndef _base_bytes",
        (f"{T_MEMPLAN}::test_probing_puts_the_module_back_as_it_was",),
    ),
    Mutation(
        "memory probe draws from the training run's RNG",
        MEMPLAN,
        '        with torch.random.fork_rng(devices=[device] if device.type == "cuda" else []):\n'
        "            _release_cpu_memory()\n            yield",
        "        if True:\n            _release_cpu_memory()\n            yield",
        (f"{T_MEMPLAN}::test_probing_puts_the_module_back_as_it_was",),
    ),
    Mutation(
        "step base without the gradients and Adam's moments",
        MEMPLAN,
        "    return held + 3 * params",
        "    return held + params",
        (
            f"{T_MEMPLAN}::"
            "test_base_bytes_are_what_the_process_holds_plus_gradients_and_adam_moments",
        ),
    ),
    Mutation(
        "pretrain-task plans a batch larger than its split's frames",
        MEMPLAN,
        "    n = objective.batch_len(batch)\n",
        "    n = max(objective.batch_len(batch), 8)\n",
        (f"{T_MEMPLAN}::test_pretrain_task_plans_its_step_against_the_memory",),
    ),
    Mutation(
        "eval inference form not row-streamed",
        "enhance/evaluate.py",
        "    return stream_for(model, torch.device(device))[0]",
        "    return model",
        ("tests/test_cli_conventions.py::test_eval_task_runs_the_enhancer_as_enhance_eval_does",),
    ),
    # issue 29: the models' registered facts (ModelInfo) and the one padding function
    Mutation(
        "deraindrop registered without its input multiple (a 30 px crop accepted)",
        "enhance/models/deraindrop.py",
        'INFO = ModelInfo(input_multiple=4, default_loss="deraindrop")',
        'INFO = ModelInfo(default_loss="deraindrop")',
        (
            "tests/test_faults.py::test_a_training_that_fails_before_its_first_step_frees_the_folder",
            "tests/test_models_info.py",
        ),
    ),
    Mutation(
        "frames padded by edge replication, not reflection",
        "enhance/padding.py",
        'x = F.pad(x, (0, pw, 0, ph), mode="replicate" if too_short else mode)',
        'x = F.pad(x, (0, pw, 0, ph), mode="replicate")',
        ("tests/test_apply.py::test_checkpoint_output_equals_model",),
    ),
    Mutation(
        "--loss auto ignores the model's registered loss",
        "enhance/losses.py",
        'return model_info(model).default_loss if is_model(model) else "charbonnier"',
        'return "charbonnier"',
        ("tests/test_models_info.py::test_the_trainer_and_losses_read_the_info",),
    ),
    Mutation(
        "lens: drops ignore the sampled lens (the frame camera's f/6, 6 m)",
        COMPOSE,
        "        return self._seen(p, self._layers[p], p, optics)\n",
        "        return self._layers[p]\n",
        (f"{T_OPTICS}::test_the_drop_blur_is_the_thin_lens_circle_of_confusion_at_the_glass",),
    ),
    Mutation(
        "lens: streaks ignore the sampled lens",
        COMPOSE,
        "                self.camera_for(optics),\n",
        "                self.camera,\n",
        (f"{T_OPTICS}::test_the_renderer_sees_through_the_sampled_lens",),
    ),
    Mutation(
        "lens: hyperfocal distance without its + f",
        "weathergen/camera.py",
        "return float(f * f / (n * float(coc_m)) + f)",
        "return float(f * f / (n * float(coc_m)))",
        (f"{T_OPTICS}::test_focus_is_the_hyperfocal_distance_of_a_two_pixel_circle_of_confusion",),
    ),
    Mutation(
        "lens: circle of confusion counted in rendered pixels (focus depends on the size)",
        "weathergen/sampling.py",
        "return cfg.coc_px * camera.sensor_width_mm() * 1e-3 / cfg.sensor_px",
        "return cfg.coc_px * camera.focal_length_mm * 1e-3 / camera.fx",
        (f"{T_OPTICS}::test_focus_is_the_hyperfocal_distance_of_a_two_pixel_circle_of_confusion",),
    ),
    Mutation(
        "lens: f-number drawn from f/1.0",
        "weathergen/sampling.py",
        "n = _uniform(rng, *cfg.f_number, cfg.f_number_log)",
        "n = _uniform(rng, 1.0, cfg.f_number[1], cfg.f_number_log)",
        (f"{T_OPTICS}::test_f_numbers_are_drawn_in_the_dash_camera_range_log_uniformly",),
    ),
    Mutation(
        "lens: f-number uniform, not log-uniform",
        "weathergen/sampling.py",
        "    if log:\n        return float(np.exp(",
        "    if False:\n        return float(np.exp(",
        (f"{T_OPTICS}::test_f_numbers_are_drawn_in_the_dash_camera_range_log_uniformly",),
    ),
    Mutation(
        "lens: drop defocus sigma c / 2 instead of the disc's c / 4",
        DROPS,
        "return float(camera.circle_of_confusion_px(glass_distance_m)) / 4.0",
        "return float(camera.circle_of_confusion_px(glass_distance_m)) / 2.0",
        (f"{T_OPTICS}::test_the_drop_blur_is_the_thin_lens_circle_of_confusion_at_the_glass",),
    ),
    Mutation(
        "lens: not recorded in the params row",
        "weathergen/sampling.py",
        'row["f_number"], row["focus_m"] = vp.optics.f_number, vp.optics.focus_m',
        'row["f_number"], row["focus_m"] = 6.0, 6.0',
        (f"{T_OPTICS}::test_rows_record_the_lens_and_replay_bit_for_bit",),
    ),
    Mutation(
        "lens: older rows given a dash camera's lens",
        "weathergen/sampling.py",
        '        out["f_number"] = camera.f_number\n',
        '        out["f_number"] = 2.0\n',
        (f"{T_OPTICS}::test_older_shards_without_the_lens_read_and_replay_with_f6_at_6m",),
    ),
    Mutation(
        "lens: one per variant in synth, not one per frame",
        "weathergen/sampling.py",
        'shared = sample_optics(stream, cfg, camera) if cfg.lens == "frame" else None',
        "shared = None",
        (
            f"{T_OPTICS}::test_one_lens_per_frame_is_the_first_per_variant_lens_and_changes_no_"
            "other_draw",
        ),
    ),
    Mutation(
        "lens: one per variant in a sequence, not one per sequence",
        "weathergen/sequences.py",
        "base = [replace(vp, optics=lens) for vp in sample_variants(sampling, self.seed, camera)]",
        'base = sample_variants(replace(sampling, lens="variant"), self.seed, camera)',
        ("tests/test_sequences.py::test_one_camera_films_a_sequence",),
    ),
    Mutation(
        "crop: flipped boxes keep x1 <-> x2 unswapped",
        "enhance/augment.py",
        "flipped[:, [0, 2]] = p.width - boxes[:, [2, 0]]",
        "flipped[:, [0, 2]] = p.width - boxes[:, [0, 2]]",
        (T_AUGMENT,),
    ),
    Mutation(
        "crop: lane points outside the window kept",
        "enhance/augment.py",
        "inside = (lanes >= 0) & keep[None] & (x >= 0) & (x < p.width)",
        "inside = (lanes >= 0) & keep[None]",
        (T_AUGMENT,),
    ),
]


def scratch_copy(dest: Path) -> None:
    """The working tree's tracked and untracked-not-ignored files, copied under ``dest``."""
    files = subprocess.run(
        ["git", "ls-files", "-z", "--cached", "--others", "--exclude-standard"],
        cwd=REPO,
        capture_output=True,
        check=True,
    ).stdout.split(b"\0")
    for name in filter(None, files):
        src = REPO / os.fsdecode(name)
        if src.is_file():
            target = dest / os.fsdecode(name)
            target.parent.mkdir(parents=True, exist_ok=True)
            shutil.copy2(src, target)


def check_list(mutations: list[Mutation], root: Path) -> None:
    """Stop with a message unless every old text occurs exactly once in its file."""
    bad = []
    for m in mutations:
        text = (root / m.file).read_text()
        n = text.count(m.old)
        if n != 1:
            bad.append(f"{m.name}: old text found {n} times in {m.file}: {m.old!r}")
    if bad:
        sys.exit("mutation list out of sync with the code:\n  " + "\n  ".join(bad))


def run_tests(root: Path, tests: tuple[str, ...], timeout: float) -> tuple[str, float, str]:
    """(outcome, seconds, last output line) of ``pytest -x tests`` in ``root``."""
    env = dict(os.environ, PYTHONPATH=str(root), OMP_NUM_THREADS="1")
    env.pop("WORLD_SIZE", None)
    cmd = [sys.executable, "-m", "pytest", "-q", "-x", "-p", "no:xdist", "-p", "no:cacheprovider"]
    t0 = time.perf_counter()
    try:
        res = subprocess.run(
            [*cmd, *tests], cwd=root, env=env, capture_output=True, text=True, timeout=timeout
        )
    except subprocess.TimeoutExpired:
        return "timeout", time.perf_counter() - t0, ""
    dt = time.perf_counter() - t0
    lines = [x for x in res.stdout.strip().splitlines() if x.strip()]
    tail = lines[-1] if lines else res.stderr.strip()[-200:]
    if res.returncode == 0:
        return "survived", dt, tail
    if res.returncode == 1:
        return "killed", dt, tail
    return "error", dt, tail


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--only", default="", help="comma-separated substrings of mutation names")
    ap.add_argument("--timeout", type=float, default=600.0, help="seconds per mutation")
    ap.add_argument("--list", action="store_true", help="print the mutations and exit")
    ap.add_argument("--no-baseline", action="store_true", help="skip the unmutated run")
    args = ap.parse_args(argv)
    chosen = MUTATIONS
    if args.only:
        keys = [k.strip().lower() for k in args.only.split(",") if k.strip()]
        chosen = [m for m in MUTATIONS if any(k in m.name.lower() for k in keys)]
        if not chosen:  # else pytest would get no test ids and run the whole suite
            ap.error(f"--only {args.only!r} matches no mutation name (see --list)")
    check_list(MUTATIONS, REPO)
    if args.list:
        for i, m in enumerate(chosen, 1):
            print(f"{i:2d}. {m.name} ({m.file}): {' '.join(m.tests)}")
        return 0
    with tempfile.TemporaryDirectory(prefix="mutate-") as tmp:
        root = Path(tmp)
        scratch_copy(root)
        check_list(chosen, root)
        if not args.no_baseline:
            tests = tuple(dict.fromkeys(t for m in chosen for t in m.tests))
            outcome, dt, tail = run_tests(root, tests, args.timeout * 2)
            ok = outcome == "survived"  # every test passed
            print(
                f"baseline (unmutated): {'pass' if ok else outcome} in {dt:.0f} s: {tail}",
                file=sys.stderr,
            )
            if not ok:
                sys.exit("the listed tests do not pass on the unmutated tree; fix that first")
        rows = []
        for i, m in enumerate(chosen, 1):
            path = root / m.file
            original = path.read_text()
            path.write_text(original.replace(m.old, m.new, 1))
            try:
                outcome, dt, tail = run_tests(root, m.tests, args.timeout)
            finally:
                path.write_text(original)
            print(f"[{i}/{len(chosen)}] {m.name}: {outcome} ({dt:.0f} s) {tail}", file=sys.stderr)
            rows.append((m, outcome, dt, tail))
    print("| # | mutation | file | tests | result | s |")
    print("|---|---|---|---|---|---|")
    for i, (m, outcome, dt, _) in enumerate(rows, 1):
        tests = ", ".join(t.removeprefix("tests/") for t in m.tests)
        print(f"| {i} | {m.name} | {m.file} | {tests} | {outcome} | {dt:.0f} |")
    killed = sum(r[1] in ("killed", "timeout") for r in rows)
    print(f"\n{killed} of {len(rows)} killed")
    return 0 if all(r[1] in ("killed", "timeout") for r in rows) else 1


if __name__ == "__main__":
    sys.exit(main())
