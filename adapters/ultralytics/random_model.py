"""Ultralytics models with seeded random weights, built offline from Ultralytics' own yaml files (yolov8n,
yolov8n-seg, yolov8n-cls): a real checkpoint or ONNX export for the tests and benchmarks, with nothing
downloaded. torch and ultralytics (the ``torch`` extra) are imported when a model is built."""

from __future__ import annotations

import contextlib
import os
import shutil
from pathlib import Path
from typing import Any

FONTS = Path("/usr/share/fonts")


def offline_settings(folder: Path) -> None:
    """Ultralytics' settings in ``folder``, with a local font as its Arial.ttf (stops its font download), offline,
    one torch thread. It sets the process environment: a caller that must restore it saves ``os.environ`` first."""
    import torch

    (folder / "Ultralytics").mkdir(exist_ok=True)
    font = next(iter(FONTS.rglob("DejaVuSans.ttf")), None) if FONTS.exists() else None
    if font is not None:
        shutil.copy(font, folder / "Ultralytics" / "Arial.ttf")
    os.environ.update(YOLO_OFFLINE="1", YOLO_AUTOINSTALL="0", YOLO_CONFIG_DIR=str(folder), HF_HUB_OFFLINE="1")
    torch.set_num_threads(1)


def _random_model(yaml_name: str) -> Any:
    """``yaml_name`` with torch seeded 0; a detection or segmentation model named as a trained one is (a yaml-built
    model is named "0".."79"; yolov8n.pt carries the COCO names of Ultralytics' coco.yaml, which an export writes
    as metadata)."""
    import torch
    import ultralytics
    import yaml

    torch.manual_seed(0)
    model = ultralytics.YOLO(yaml_name)
    if not yaml_name.endswith("-cls.yaml"):
        coco = Path(ultralytics.__file__).parent / "cfg" / "datasets" / "coco.yaml"
        model.model.names = yaml.safe_load(coco.read_text())["names"]
    return model


def random_checkpoint(folder: Path, yaml_name: str) -> Path:
    """``yaml_name`` built in ``folder`` and saved there as an Ultralytics checkpoint (``NAME-random.pt``)."""
    with contextlib.chdir(folder):
        path = folder / yaml_name.replace(".yaml", "-random.pt")
        _random_model(yaml_name).save(path)
    return path


def random_onnx_export(folder: Path, image_size: int, yaml_name: str = "yolov8n.yaml") -> Path:
    """``yaml_name`` built in ``folder`` and exported there to ONNX at ``image_size`` (the file's path)."""
    with contextlib.chdir(folder):
        exported = _random_model(yaml_name).export(format="onnx", imgsz=image_size, simplify=False, verbose=False)
    return folder / Path(exported).name
