"""Where the shipped recogniser weights live (trained by ``asap train recogniser --install``)."""

from pathlib import Path

DEFAULT_WEIGHTS = Path(__file__).resolve().parent / "weights" / "recogniser.pt"
