"""The object classes of every task, defined once for every layer.

Class ids are global across tasks: the YOLO class of a name is its index in
:data:`ALL_CATEGORIES`, its COCO ``category_id`` the index + 1, and the link's wire code the
index too (see ``pipeline/link/messages.py``). The peg-transfer classes come first, so a peg
dataset or model (3 classes) keeps its ids when a model learns both tasks; a skin dataset lists
all five classes (its YOLO ids 2-4 must exist in the dataset's ``names``).
"""

ALL_CATEGORIES: tuple[str, ...] = ("peg", "pole", "tool", "skin", "burn")

CATEGORIES: tuple[str, ...] = ALL_CATEGORIES[:3]
"""The peg-transfer task's classes (the shipped peg models' outputs)."""

TASK_CATEGORIES: dict[str, tuple[str, ...]] = {
    "peg": CATEGORIES,
    "skin": ("tool", "skin", "burn"),
}
"""The classes that occur in each task's scene (``meta.json`` ``task``)."""


def dataset_categories(task: str) -> tuple[str, ...]:
    """The class list a dataset of ``task`` declares (data.yaml ``names``, COCO categories):
    every global class up to the highest one the task uses, so the ids stay global."""
    last = max(ALL_CATEGORIES.index(c) for c in TASK_CATEGORIES[task])
    return ALL_CATEGORIES[:last + 1]
