"""msf3d_minimal: MSF3DDETR (camera + LiDAR fusion detection transformer) in compact PyTorch.

Conventions used everywhere (see DESIGN.md):
- model frame = the key frame's LIDAR_TOP frame, pc_range [-51.2, -51.2, -5, 51.2, 51.2, 3];
- box tensor (9): x, y, z, w, l, h, yaw, vx, vy (z = geometric center, l along the heading,
  yaw counter-clockwise from +x, velocity in m/s in the same frame);
- box code (10): cx, cy, log w, log l, cz, log h, sin, cos, vx, vy;
- classes and cameras in the official nuScenes order (`msf3d_minimal.constants`).
"""

from msf3d_minimal.constants import CAMERAS, CLASSES
from msf3d_minimal.utils import seed_everything

__version__ = "0.1.0"
__all__ = ["CAMERAS", "CLASSES", "seed_everything", "__version__"]
