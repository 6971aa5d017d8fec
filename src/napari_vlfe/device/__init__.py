"""DMD device: DLPC900 protocol, pyusb driver, a byte-level virtual device, mask-to-frame mapping."""

from napari_vlfe.device.driver import DeviceDisconnected, DeviceError, DeviceNotFound, DLPC900Driver, Microseconds
from napari_vlfe.device.frames import (
    Mla2Geometry,
    frame_to_mask,
    mask_to_bitplanes,
    mask_to_frame,
    pattern_frames,
    save_frames,
)
from napari_vlfe.device.virtual import VirtualBackend, VirtualDLPC900

__all__ = [
    "DeviceDisconnected", "DeviceError", "DeviceNotFound", "DLPC900Driver", "Microseconds", "Mla2Geometry",
    "frame_to_mask", "mask_to_bitplanes", "mask_to_frame", "pattern_frames", "save_frames", "VirtualBackend",
    "VirtualDLPC900",
]
