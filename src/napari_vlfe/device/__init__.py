"""DMD device: the DLPC900 protocol as TI's DLPU018 documents it, a pyusb driver, a virtual controller built
from the guide, DMD frames of a mask (grey levels as bit planes, exposures), and the Micro-Manager devices
(``device.mm``, extra ``micromanager``) (``docs/dmd_protocol.md``).

Where a mask's rays fall on the mirrors (``Mla2Geometry``, mask <-> binary frame) is optics:
:mod:`napari_vlfe.core.optics.mla2`.

May import: ``napari_vlfe.core`` (any of it), numpy, pyusb, libusb-package; never Qt or napari.
"""

from napari_vlfe.device.driver import (
    DeviceDisconnected,
    DeviceError,
    DeviceNotFound,
    DeviceStalled,
    DLPC900Driver,
    Microseconds,
    PatternMemoryFull,
    StoredSequence,
    list_controllers,
)
from napari_vlfe.device.frames import (
    ROUNDINGS,
    bitplane_exposures_us,
    grey_sequence_timing,
    image_to_bitplanes,
    mask_to_bitplanes,
    mask_to_dmd_frames,
    mask_to_equal_frames,
    quantise,
    save_frames,
)
from napari_vlfe.device.virtual import VirtualBackend, VirtualDLPC900

__all__ = [
    "DeviceDisconnected", "DeviceError", "DeviceNotFound", "DeviceStalled", "DLPC900Driver", "Microseconds",
    "PatternMemoryFull", "StoredSequence", "list_controllers", "bitplane_exposures_us", "grey_sequence_timing",
    "ROUNDINGS",
    "image_to_bitplanes", "mask_to_bitplanes", "mask_to_dmd_frames", "mask_to_equal_frames", "quantise",
    "save_frames", "VirtualBackend", "VirtualDLPC900",
]
