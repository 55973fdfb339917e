"""The category vocabulary shared by scenes, the renderer, perception and the metrics.

Ids are positions in ``CATEGORIES``: 0 is ``void`` (nothing hit), then the structural classes
``floor``, ``wall`` and ``door``, then object categories. The object names follow the HM3D and MP3D
ObjectNav goal sets (``HM3D_GOALS``, ``MP3D_GOALS``, named as in habitat-lab's datasets) plus the
furniture and small objects a house holds; ``misc`` takes everything else.

``PROCTHOR_TYPES`` maps every ProcTHOR ``objectType`` in the asset database to a category. ArmChair
counts as ``chair`` and Television as ``tv_monitor``, as HM3D's annotations do.
"""

from __future__ import annotations

import numpy as np

__all__ = [
    "CATEGORIES",
    "STRUCTURE",
    "HM3D_GOALS",
    "MP3D_GOALS",
    "PROCTHOR_TYPES",
    "VOID",
    "FLOOR",
    "WALL",
    "DOOR",
    "category_id",
    "category_name",
    "procthor_category",
    "palette",
]

STRUCTURE = ("void", "floor", "wall", "door")

HM3D_GOALS = ("chair", "bed", "plant", "toilet", "tv_monitor", "sofa")

MP3D_GOALS = (
    "chair", "table", "picture", "cabinet", "cushion", "sofa", "bed", "chest_of_drawers", "plant",
    "sink", "toilet", "stool", "towel", "tv_monitor", "shower", "bathtub", "counter", "fireplace",
    "gym_equipment", "seating", "clothes",
)  # fmt: skip

_OTHER_OBJECTS = (
    "nightstand", "pillow", "lamp", "desk", "shelf", "fridge", "stove", "microwave", "oven",
    "washing_machine", "garbage_can", "laptop", "book", "tv_stand", "dresser", "rug", "vase",
    "box", "appliance", "kitchenware", "tableware", "food", "decor", "toy", "misc",
)  # fmt: skip

CATEGORIES: tuple[str, ...] = STRUCTURE + tuple(
    dict.fromkeys(HM3D_GOALS + MP3D_GOALS + _OTHER_OBJECTS)
)
VOID, FLOOR, WALL, DOOR = range(4)

_INDEX = {name: i for i, name in enumerate(CATEGORIES)}

PROCTHOR_TYPES: dict[str, str] = {
    # seating and beds
    "Chair": "chair", "ArmChair": "chair", "Sofa": "sofa", "Stool": "stool", "Footstool": "stool",
    "Ottoman": "seating", "Bed": "bed", "DogBed": "misc", "Pillow": "pillow",
    # tables and storage
    "DiningTable": "table", "CoffeeTable": "table", "SideTable": "nightstand", "Desk": "desk",
    "Dresser": "chest_of_drawers", "ShelvingUnit": "shelf", "TVStand": "tv_stand",
    "CounterTop": "counter", "Safe": "cabinet", "LaundryHamper": "misc",
    # screens, plants, decor
    "Television": "tv_monitor", "Desktop": "tv_monitor", "Laptop": "laptop",
    "HousePlant": "plant", "Painting": "picture", "Vase": "vase", "Statue": "decor",
    "RoomDecor": "decor", "TableTopDecor": "decor", "Candle": "decor", "FloorLamp": "lamp",
    "DeskLamp": "lamp", "Blinds": "misc", "Window": "misc", "Doorframe": "door", "Doorway": "door",
    # bathroom
    "Toilet": "toilet", "Sink": "sink", "ShowerCurtain": "shower", "ShowerHead": "shower",
    "Towel": "towel", "HandTowel": "towel", "TowelHolder": "misc", "HandTowelHolder": "misc",
    "ToiletPaper": "misc", "ToiletPaperHanger": "misc", "SoapBar": "misc", "SoapBottle": "misc",
    "Plunger": "misc", "ScrubBrush": "misc", "Cloth": "clothes", "Boots": "clothes",
    # kitchen
    "Fridge": "fridge", "Microwave": "microwave", "Toaster": "appliance",
    "CoffeeMachine": "appliance", "Kettle": "kitchenware", "Pan": "kitchenware",
    "Pot": "kitchenware", "Ladle": "kitchenware", "Spatula": "kitchenware", "Knife": "kitchenware",
    "ButterKnife": "kitchenware", "Fork": "tableware", "Spoon": "tableware", "Bowl": "tableware",
    "Cup": "tableware", "Mug": "tableware", "Plate": "tableware", "PepperShaker": "tableware",
    "SaltShaker": "tableware", "Bottle": "tableware", "WineBottle": "tableware",
    "Apple": "food", "Bread": "food", "Egg": "food", "Lettuce": "food", "Potato": "food",
    "Tomato": "food", "DishSponge": "misc", "PaperTowelRoll": "misc", "AluminumFoil": "misc",
    "SprayBottle": "misc", "GarbageCan": "garbage_can", "GarbageBag": "garbage_can",
    # laundry, gym, toys, small things
    "WashingMachine": "washing_machine", "ClothesDryer": "washing_machine",
    "VacuumCleaner": "appliance", "Dumbbell": "gym_equipment", "BaseballBat": "gym_equipment",
    "BasketBall": "gym_equipment", "TennisRacket": "gym_equipment", "TeddyBear": "toy",
    "Book": "book", "Newspaper": "book", "Box": "box", "Cart": "misc", "WateringCan": "misc",
    "AlarmClock": "misc", "CD": "misc", "CellPhone": "misc", "CreditCard": "misc",
    "KeyChain": "misc", "Pen": "misc", "Pencil": "misc", "RemoteControl": "misc", "Watch": "misc",
    "TissueBox": "misc", "LightSwitch": "misc",
}  # fmt: skip


def category_id(name: str) -> int:
    """The id of a category name.

    Raises:
        KeyError: the name is not in ``CATEGORIES``; the message lists the goal categories.
    """
    try:
        return _INDEX[name]
    except KeyError:
        raise KeyError(
            f"unknown category {name!r}; goal categories are {', '.join(MP3D_GOALS)} "
            f"(all: eval.world.scenes.vocabulary.CATEGORIES)"
        ) from None


def category_name(idx: int) -> str:
    """The name of a category id."""
    return CATEGORIES[int(idx)]


def procthor_category(object_type: str) -> str:
    """The category of a ProcTHOR objectType; ``misc`` for types this vocabulary does not name."""
    return PROCTHOR_TYPES.get(object_type, "misc")


def palette() -> np.ndarray:
    """uint8[C, 3]: a fixed, distinguishable RGB colour per category (void black, floor grey)."""
    rng = np.random.default_rng(7)
    colours = rng.integers(40, 256, size=(len(CATEGORIES), 3)).astype(np.uint8)
    colours[VOID] = (0, 0, 0)
    colours[FLOOR] = (150, 150, 150)
    colours[WALL] = (215, 210, 200)
    colours[DOOR] = (140, 90, 50)
    return colours
