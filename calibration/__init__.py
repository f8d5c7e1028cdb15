"""Ground floor: pinhole camera model (OpenCV convention), the RGB-D frame record, rigid transforms."""

from calibration.camera import PinholeCamera
from calibration.frame import RGBDFrame

__all__ = ["PinholeCamera", "RGBDFrame"]
