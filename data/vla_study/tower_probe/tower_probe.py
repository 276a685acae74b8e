"""Issue 24 probe: do a vision tower's frozen features say where each cube is, on scenes never seen?

A spatial-softmax readout (course_lib.vla.seeing.SeeingHead, one-hot cell index appended so it knows each cell)
is trained on frozen features of 3000 random renders and measured on 300 fresh ones, and on 300 fresh ones with
the arm near home (every episode's first frame). Towers: the camera ACT's ResNet-18 (trained on 200 red-cube
demonstrations) and the shipped VLM stage's tower (data/vla_vlm); the floor is always answering the average place.
usage: tower_probe.py <act run dir> [<randomized act run dir>]
"""
import json
import sys
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
import torch

from course_lib.config import DATA_DIR
from course_lib.rollout import LeRobotBatchPolicy
from course_lib.vla.renders import FRESH_SEED, RenderSettings, render_scenes
from course_lib.vla.seeing import TARGETS, SeeingHead, normalised_targets, to_metres

torch.manual_seed(0)
import os
N_TRAIN, N_TEST, STEPS = (int(v) for v in os.environ.get("PROBE_SIZES", "3000,300,3000").split(","))
settings = RenderSettings()
t0 = time.time()
train = render_scenes(1_000_000, N_TRAIN, settings, progress=False)
fresh = render_scenes(FRESH_SEED, N_TEST, settings)
home = render_scenes(FRESH_SEED + 500_000, N_TEST, replace(settings, home_pose_rate=1.0))
print(f"rendered in {time.time() - t0:.0f} s", flush=True)


def act_tokens(checkpoint, images):
    policy = LeRobotBatchPolicy(checkpoint)
    backbone = policy.policy.model.backbone
    out = []
    with torch.inference_mode():
        for start in range(0, len(images), 200):
            chunk = images[start:start + 200]
            batch = policy._batch({"state": np.zeros((len(chunk), 6), np.float32), "front": chunk}, ["x"] * len(chunk))
            features = backbone(batch["observation.images.front"])["feature_map"]  # (B, 512, 3, 4)
            out.append(features.flatten(2).transpose(1, 2))
    return torch.cat(out)


def vlm_tokens(folder, images):
    from course_lib.vla.vlm import load_vlm
    from course_lib.vla.data import resize_frames
    from course_lib.vla.prompt import pixel_values_from_frames

    model, processor = load_vlm(folder)
    model.eval()
    images = resize_frames(images, processor.image_processor.size["height"])
    out = []
    with torch.inference_mode():
        for start in range(0, len(images), 200):
            pixels = pixel_values_from_frames(processor, images[start:start + 200])
            out.append(torch.stack(list(model.model.get_image_features(pixel_values=pixels).pooler_output)))
    return torch.cat(out)


def with_cells(tokens):
    cells = torch.eye(tokens.shape[1]).expand(tokens.shape[0], -1, -1)
    return torch.cat([tokens.float(), cells], dim=-1)


def probe(name, tokens_of):
    t = time.time()
    x_train, x_fresh, x_home = (with_cells(tokens_of(r.images)) for r in (train, fresh, home))
    y_train = normalised_targets(train, np.arange(len(train))).float()
    mean, std = x_train.mean((0, 1)), x_train.std((0, 1)) + 1e-6
    head = SeeingHead(x_train.shape[-1])
    optimizer = torch.optim.Adam(head.parameters(), lr=3e-3)
    for step in range(STEPS):
        idx = torch.randint(0, len(x_train), (256,))
        target = y_train[idx]
        present = torch.isfinite(target[..., 0])
        error = (head((x_train[idx] - mean) / std) - torch.nan_to_num(target)).abs().sum(-1)
        loss = (error * present).sum() / present.sum()
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
    row = {"tower": name}
    for split, x, renders in (("fresh", x_fresh, fresh), ("fresh_home_pose", x_home, home)):
        with torch.no_grad():
            guess = to_metres(head((x - mean) / std))
        truth = to_metres(normalised_targets(renders, np.arange(len(renders))))
        errors = 1000 * np.linalg.norm(guess - truth, axis=-1)  # (N, K) NaN where absent
        on_table = np.concatenate([renders.on_table, np.ones((len(renders), 1), bool)], axis=1)
        errors = np.where(on_table, errors, np.nan)
        row[f"{split}_cube_mm_mean"] = round(float(np.nanmean(errors[:, :-1])), 1)
        row[f"{split}_cube_mm_median"] = round(float(np.nanmedian(errors[:, :-1])), 1)
        for k, target in enumerate(TARGETS):
            row[f"{split}_{target}_mm"] = round(float(np.nanmean(errors[:, k])), 1)
    row["wall_s"] = round(time.time() - t, 1)
    print(json.dumps(row), flush=True)
    return row


def average_place_row():
    """The floor: always answer each target's average place over the training renders."""
    train_truth = to_metres(normalised_targets(train, np.arange(len(train))))
    average = np.nanmean(train_truth, axis=0)
    row = {"tower": "always_the_average_place"}
    for split, renders in (("fresh", fresh), ("fresh_home_pose", home)):
        truth = to_metres(normalised_targets(renders, np.arange(len(renders))))
        errors = 1000 * np.linalg.norm(average[None] - truth, axis=-1)
        on_table = np.concatenate([renders.on_table, np.ones((len(renders), 1), bool)], axis=1)
        errors = np.where(on_table, errors, np.nan)
        row[f"{split}_cube_mm_mean"] = round(float(np.nanmean(errors[:, :-1])), 1)
        row[f"{split}_cube_mm_median"] = round(float(np.nanmedian(errors[:, :-1])), 1)
    print(json.dumps(row), flush=True)
    return row


rows = [average_place_row()]
runs = sys.argv[1:]
for run in runs:
    ckpt = Path(run) / "checkpoints" / "best" / "pretrained_model"
    rows.append(probe(f"act_resnet18_{Path(run).name}", lambda im, c=ckpt: act_tokens(c, im)))
rows.append(probe("vlm_stage_tower_data_vla_vlm", lambda im: vlm_tokens(DATA_DIR / "vla_vlm", im)))
Path(os.environ.get("PROBE_OUT", "workspace/results/tower_probe.json")).write_text(json.dumps(rows, indent=1))
