"""DMD device: the DLPC900 protocol as TI's DLPU018 documents it, a pyusb driver, a virtual controller built
from the guide, and the mask-to-frames mapping through MLA2 (``docs/dmd_protocol.md``)."""

from napari_vlfe.device.driver import DeviceDisconnected, DeviceError, DeviceNotFound, DLPC900Driver, Microseconds
from napari_vlfe.device.frames import (
    Mla2Geometry,
    frame_to_mask,
    mask_to_bitplanes,
    mask_to_dmd_frames,
    mask_to_equal_frames,
    mask_to_frame,
    pattern_frames,
    save_frames,
)
from napari_vlfe.device.virtual import VirtualBackend, VirtualDLPC900

__all__ = [
    "DeviceDisconnected", "DeviceError", "DeviceNotFound", "DLPC900Driver", "Microseconds", "Mla2Geometry",
    "frame_to_mask", "mask_to_bitplanes", "mask_to_dmd_frames", "mask_to_equal_frames", "mask_to_frame", "pattern_frames", "save_frames", "VirtualBackend",
    "VirtualDLPC900",
]
