"""Names: AI2-THOR object types, the COCO-80 classes a real detector can name, natural words.

Written down once: the oracle detector, the real COCO detectors and the zero-shot episode
split all use this table, so "detectable" means the same thing everywhere.
"""

from __future__ import annotations

import re

COCO80_CLASSES = (
    "person", "bicycle", "car", "motorcycle", "airplane", "bus", "train", "truck", "boat", "traffic light",
    "fire hydrant", "stop sign", "parking meter", "bench", "bird", "cat", "dog", "horse", "sheep", "cow",
    "elephant", "bear", "zebra", "giraffe", "backpack", "umbrella", "handbag", "tie", "suitcase", "frisbee",
    "skis", "snowboard", "sports ball", "kite", "baseball bat", "baseball glove", "skateboard", "surfboard",
    "tennis racket", "bottle", "wine glass", "cup", "fork", "knife", "spoon", "bowl", "banana", "apple",
    "sandwich", "orange", "broccoli", "carrot", "hot dog", "pizza", "donut", "cake", "chair", "couch",
    "potted plant", "bed", "dining table", "toilet", "tv", "laptop", "mouse", "remote", "keyboard",
    "cell phone", "microwave", "oven", "toaster", "sink", "refrigerator", "book", "clock", "vase", "scissors",
    "teddy bear", "hair drier", "toothbrush",
)

# AI2-THOR type -> the COCO-80 class a COCO detector would report for it.
THOR_TO_COCO: dict[str, str] = {
    "Apple": "apple", "ArmChair": "chair", "BaseballBat": "baseball bat", "BasketBall": "sports ball",
    "Bed": "bed", "Book": "book", "Bottle": "bottle", "Bowl": "bowl", "ButterKnife": "knife",
    "CellPhone": "cell phone", "Chair": "chair", "Cup": "cup", "DiningTable": "dining table", "Fork": "fork",
    "Fridge": "refrigerator", "HousePlant": "potted plant", "Knife": "knife", "Laptop": "laptop",
    "Microwave": "microwave", "Mug": "cup", "RemoteControl": "remote", "Sink": "sink", "Sofa": "couch",
    "Spoon": "spoon", "TeddyBear": "teddy bear", "Television": "tv", "TennisRacket": "tennis racket",
    "Toaster": "toaster", "Toilet": "toilet", "Vase": "vase", "WineBottle": "bottle", "AlarmClock": "clock",
}

# Room fixtures and the surfaces that are workspaces themselves: never detection or search targets.
STRUCTURAL_TYPES = frozenset({
    "Floor", "Wall", "Ceiling", "Window", "Blinds", "Curtains", "LightSwitch", "StoveKnob", "StoveBurner",
    "Faucet", "ShowerHead", "Mirror", "Painting", "Poster", "Shelf", "ShelvingUnit", "CounterTop", "Cabinet",
    "Drawer", "SinkBasin", "BathtubBasin", "ShowerDoor", "ShowerGlass", "TowelHolder", "ToiletPaperHanger",
})

# Types whose words a person (and an LVLM) would say differently from the split CamelCase.
_NATURAL = {
    "CounterTop": "countertop", "SinkBasin": "sink", "StoveBurner": "stove", "HousePlant": "houseplant",
    "KeyChain": "keychain", "TVStand": "tv stand", "CD": "cd", "BasketBall": "basketball",
    "DishSponge": "dish sponge", "GarbageCan": "garbage can", "ShelvingUnit": "shelving unit",
    "Fridge": "fridge", "ArmChair": "armchair", "Footstool": "footstool", "DogBed": "dog bed",
}


def natural_name(thor_type: str) -> str:
    """``"DiningTable" -> "dining table"``, ``"CounterTop" -> "countertop"``."""
    if thor_type in _NATURAL:
        return _NATURAL[thor_type]
    return " ".join(re.findall(r"[A-Z]+(?![a-z])|[A-Z][a-z]*|[a-z]+|\d+", thor_type)).lower()


def coco_label(thor_type: str) -> str | None:
    """The COCO-80 class for a type, or None when a COCO detector can't name it."""
    return THOR_TO_COCO.get(thor_type)


def is_detectable(thor_type: str) -> bool:
    return thor_type in THOR_TO_COCO
