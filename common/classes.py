"""The object classes of the peg-transfer scene, defined once for every layer.

The YOLO class of a name is its index; its COCO ``category_id`` is the index + 1; the link's
wire code for a class is the index too (see ``pipeline/link/messages.py``).
"""

CATEGORIES: tuple[str, ...] = ("peg", "pole", "tool")
