"""models subpackage (see DESIGN.md): backbones, necks, LiDAR encoders, the MSF3DDETR head.

Public here: `BoxCoder` (box code <-> box tensor, NMS-free decoding) and `build_detector(cfg)`.
`build_detector` imports the detector lazily, so this package imports even when optional parts
(e.g. a LiDAR encoder) are being worked on.
"""

from msf3d_minimal.models.box_coder import BoxCoder


def build_detector(cfg):
    """The MSF3DDETR detector for ``cfg`` (a `msf3d_minimal.config.Config`); see
    `msf3d_minimal.models.detector.MSF3DDETR`."""
    from msf3d_minimal.models.detector import MSF3DDETR

    return MSF3DDETR(cfg)


__all__ = ["BoxCoder", "build_detector"]
