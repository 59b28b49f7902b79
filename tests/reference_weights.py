"""Rebuild the deterministic weights of the official MonoPCC reference networks from a key TSV.

The rule is the one written in tests/reference/official_monopcc/README.md: row i is drawn from a
generator seeded with i according to its role, weights scaled by gain/sqrt(fan_in), and a row that
aliases an earlier one is the very same tensor object.
"""
import csv
import json
import math
from collections import OrderedDict
from pathlib import Path

import torch

TSV_NAMES = ("depth_encoder", "depth_decoder", "pose_encoder", "pose_decoder")


def weight_gain(tsv_name: str, shape: tuple) -> float:
    """The gain the reference README gives for a weight of `shape` in the TSV `tsv_name`."""
    if tsv_name == "depth_encoder":
        return 0.5 if len(shape) == 4 and shape[1] == 1 else 1.0
    if tsv_name == "depth_decoder":
        return math.sqrt(2.0)
    if tsv_name in ("pose_encoder", "pose_decoder"):
        return 1.0
    raise ValueError(f"no gain rule for {tsv_name!r}; expected one of {TSV_NAMES}")


def read_rows(tsv_path: Path) -> list:
    """The TSV rows as dicts, with `index`, `alias_of_index` as int and `shape` as a tuple."""
    with open(tsv_path, newline="") as handle:
        rows = list(csv.DictReader(handle, delimiter="\t"))
    for row in rows:
        row["index"] = int(row["index"])
        row["alias_of_index"] = int(row["alias_of_index"])
        row["shape"] = tuple(json.loads(row["shape"]))
    return rows


def generate(row: dict, gain: float) -> torch.Tensor:
    """The tensor of one non-alias row, drawn with its own seed."""
    shape, role = row["shape"], row["role"]
    if role == "norm_num_batches_tracked":
        return torch.zeros(shape, dtype=torch.int64)
    g = torch.Generator().manual_seed(row["index"])
    if role == "norm_running_var":
        return 1.0 + 0.1 * torch.rand(shape, generator=g)
    if role == "norm_weight":
        return 1.0 + 0.1 * torch.randn(shape, generator=g)
    if role in ("norm_bias", "norm_running_mean"):
        return 0.1 * torch.randn(shape, generator=g)
    if role == "bias":
        return 0.02 * torch.randn(shape, generator=g)
    if role == "weight_fanin":
        return torch.randn(shape, generator=g) * (gain / math.sqrt(math.prod(shape[1:])))
    raise ValueError(f"unknown role {role!r} in row {row['index']} ({row['name']})")


def reference_state_dict(reference_dir: Path, tsv_name: str) -> "OrderedDict[str, torch.Tensor]":
    """The state dict of `<tsv_name>_keys.tsv`, in file order; aliases share one tensor object."""
    rows = read_rows(Path(reference_dir) / f"{tsv_name}_keys.tsv")
    tensors = []
    for row in rows:
        alias = row["alias_of_index"]
        tensors.append(tensors[alias] if alias >= 0 else generate(row, weight_gain(tsv_name, row["shape"])))
    return OrderedDict((row["name"], tensor) for row, tensor in zip(rows, tensors))


def sum_mismatches(reference_dir: Path, tsv_name: str, state_dict: dict, rtol: float = 1e-9) -> list:
    """Names whose tensor sum differs from the TSV's `sum` column by more than rtol (relative)."""
    bad = []
    for row in read_rows(Path(reference_dir) / f"{tsv_name}_keys.tsv"):
        expected = float(row["sum"])
        got = state_dict[row["name"]].double().sum().item()
        if abs(got - expected) > rtol * max(abs(expected), 1e-12) + 1e-12:
            bad.append(row["name"])
    return bad
