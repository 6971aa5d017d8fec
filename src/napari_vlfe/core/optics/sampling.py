"""Optical model of a light-field microscope side and its sampling.

A *side* is an objective, a microlens array (MLA), a pixel device behind it (camera or DMD) and a
wavelength. The imaging side is MLA1 + camera + emission wavelength; the illumination side is
MLA2 + DMD + excitation wavelength. All lengths are micrometres (``*_um``); wavelengths are
stored in nanometres as users quote them (``wavelength_nm``) and converted here.

The sampling formulas are those of Schedl & Bimber (Sci. Rep. 6, 29193, 2016), Discussion, which
follow Levoy et al. (2006) for light-field microscopes.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

__all__ = [
    "Objective",
    "MicrolensArray",
    "PixelDevice",
    "OpticalSide",
    "OpticalSetup",
    "SideSampling",
]

# Sparrow's criterion: two points are just resolved at 0.47 lambda / NA (paper, Discussion).
SPARROW_FACTOR = 0.47


def _require_positive(name: str, value: float) -> float:
    try:
        value = float(value)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be a positive number, got {value!r}") from None
    if not math.isfinite(value) or value <= 0:
        raise ValueError(f"{name} must be a positive finite number, got {value!r}")
    return value


@dataclass(frozen=True)
class Objective:
    """Microscope objective.

    Parameters
    ----------
    magnification : float
        Lateral magnification M (> 0), e.g. 60 for a 60x objective with its design tube lens.
    numerical_aperture : float
        NA, in (0, immersion_index).
    immersion_index : float
        Refractive index n of the medium between sample and front lens (air 1, water 1.33).
    tube_lens_focal_length_mm : float
        Focal length of the tube lens the magnification refers to (Nikon: 200 mm).
    """

    magnification: float
    numerical_aperture: float
    immersion_index: float = 1.0
    tube_lens_focal_length_mm: float = 200.0

    def __post_init__(self):
        object.__setattr__(self, "magnification", _require_positive("objective.magnification", self.magnification))
        object.__setattr__(
            self, "numerical_aperture", _require_positive("objective.numerical_aperture", self.numerical_aperture)
        )
        n = _require_positive("objective.immersion_index", self.immersion_index)
        if n < 1.0:
            raise ValueError(f"objective.immersion_index must be >= 1 (vacuum), got {n}")
        object.__setattr__(self, "immersion_index", n)
        object.__setattr__(
            self,
            "tube_lens_focal_length_mm",
            _require_positive("objective.tube_lens_focal_length_mm", self.tube_lens_focal_length_mm),
        )
        if self.numerical_aperture >= n:
            raise ValueError(
                f"objective.numerical_aperture must be smaller than objective.immersion_index "
                f"(NA = n sin(theta) < n), got NA = {self.numerical_aperture} with n = {n}"
            )


@dataclass(frozen=True)
class MicrolensArray:
    """Square microlens array at the intermediate image plane.

    Parameters
    ----------
    pitch_um : float
        Lenslet pitch m (centre-to-centre distance) in um.
    focal_length_um : float
        Lenslet focal length in um.
    sensor_distance_um : float, optional
        Distance from the array to the sensor (napari-LF's ``ulens_focal_distance``); None: the
        focal length (the sensor in the lenslets' back focal plane). The wave PSF propagates the
        field over it; the ray model's directions come from the NA and do not depend on it.
    """

    pitch_um: float
    focal_length_um: float
    sensor_distance_um: float | None = None

    def __post_init__(self):
        object.__setattr__(self, "pitch_um", _require_positive("microlens_array.pitch_um", self.pitch_um))
        object.__setattr__(
            self, "focal_length_um", _require_positive("microlens_array.focal_length_um", self.focal_length_um)
        )
        if self.sensor_distance_um is not None:
            distance = _require_positive("microlens_array.sensor_distance_um", self.sensor_distance_um)
            # the focal length itself is the default: one set-up, one description
            object.__setattr__(self, "sensor_distance_um", None if distance == self.focal_length_um else distance)

    @property
    def sensor_distance(self) -> float:
        """Array-to-sensor distance (um): ``sensor_distance_um``, else the focal length."""
        return self.focal_length_um if self.sensor_distance_um is None else self.sensor_distance_um

    @property
    def f_number(self) -> float:
        """f-number of one lenslet, focal length / pitch."""
        return self.focal_length_um / self.pitch_um


@dataclass(frozen=True)
class PixelDevice:
    """A pixelated device behind the MLA: a camera sensor or a DMD.

    Parameters
    ----------
    pixel_pitch_um : float
        Pixel pitch p in um (as seen at the MLA's back focal plane; the relay is 1:1).
    width_px, height_px : int
        Resolution in pixels.
    kind : {"camera", "dmd"}
        What the device is.
    """

    pixel_pitch_um: float
    width_px: int
    height_px: int
    kind: str = "camera"

    def __post_init__(self):
        object.__setattr__(self, "pixel_pitch_um", _require_positive("device.pixel_pitch_um", self.pixel_pitch_um))
        for name in ("width_px", "height_px"):
            value = getattr(self, name)
            if isinstance(value, bool) or not float(value).is_integer() or value < 1:
                raise ValueError(f"device.{name} must be a positive whole number of pixels, got {value!r}")
            object.__setattr__(self, name, int(value))
        if self.kind not in ("camera", "dmd"):
            raise ValueError(f"device.kind must be 'camera' or 'dmd', got {self.kind!r}")

    @property
    def width_um(self) -> float:
        return self.width_px * self.pixel_pitch_um

    @property
    def height_um(self) -> float:
        return self.height_px * self.pixel_pitch_um


@dataclass(frozen=True)
class SideSampling:
    """Derived sampling of one side; every length in um (see :meth:`OpticalSide.sampling`)."""

    sparrow_spot_um: float
    pixels_per_lenslet: float
    resolvable_directions: float
    directions: float
    directions_limited_by: str
    depth_of_field_um: float
    focusable_range_um: float
    lateral_sample_spacing_um: float
    field_of_view_um: tuple[float, float]
    lenslets: tuple[int, int]
    objective_f_number: float
    microlens_f_number: float
    matching_microlens_focal_length_um: float

    def as_rows(self) -> list[tuple[str, str, str]]:
        """(quantity, value, meaning) rows for tables."""
        fov = self.field_of_view_um
        return [
            ("o", f"{self.sparrow_spot_um:.3f} um", "Sparrow spot at the MLA, 0.47 lambda M / NA"),
            ("m/p", f"{self.pixels_per_lenslet:.3f}", "device pixels per lenslet"),
            ("m/o", f"{self.resolvable_directions:.3f}", "diffraction-resolvable directions"),
            ("D", f"{self.directions:.3f}", f"directions per lenslet (limited by {self.directions_limited_by})"),
            ("S", f"{self.depth_of_field_um:.3f} um", "axial depth of field, (2 + D) lambda n / (2 NA^2)"),
            ("F", f"{self.focusable_range_um:.3f} um", "focusable range, (2 + D^2) lambda n / (2 NA^2)"),
            ("m/M", f"{self.lateral_sample_spacing_um:.4f} um", "lateral sample spacing (lenslet size in sample)"),
            ("FOV", f"{fov[0]:.1f} x {fov[1]:.1f} um", "field of view (width x height) in the sample"),
            ("lenslets", f"{self.lenslets[0]} x {self.lenslets[1]}", "whole lenslets on the device (x by y)"),
            ("N_obj", f"{self.objective_f_number:.2f}", "image-side f-number of the objective, M / (2 NA)"),
            ("N_mla", f"{self.microlens_f_number:.2f}", "f-number of the lenslets, f / m"),
            ("f_match", f"{self.matching_microlens_focal_length_um:.1f} um", "lenslet focal length matching the NA"),
        ]


@dataclass(frozen=True)
class OpticalSide:
    """One side of the microscope: objective + MLA + pixel device + wavelength.

    Parameters
    ----------
    objective : Objective
    microlens_array : MicrolensArray
    device : PixelDevice
    wavelength_nm : float
        Emission wavelength on the imaging side, excitation wavelength on the illumination side.
    name : str
        ``"imaging"`` or ``"illumination"`` (free text is accepted for other uses).
    """

    objective: Objective
    microlens_array: MicrolensArray
    device: PixelDevice
    wavelength_nm: float
    name: str = "imaging"

    def __post_init__(self):
        wl = _require_positive(f"{self.name}.wavelength_nm", self.wavelength_nm)
        if not 100.0 <= wl <= 20000.0:
            raise ValueError(
                f"{self.name}.wavelength_nm must be between 100 and 20000 nm (optical), got {wl}; "
                "was it given in um or m?"
            )
        object.__setattr__(self, "wavelength_nm", wl)
        pitch = self.microlens_array.pitch_um
        if self.device.width_um < pitch or self.device.height_um < pitch:
            raise ValueError(
                f"{self.name}.device is {self.device.width_um:g} x {self.device.height_um:g} um, smaller than "
                f"one lenslet ({pitch:g} um); expected at least one lenslet on the device in each direction"
            )

    # --- elementary quantities -------------------------------------------------------------
    @property
    def wavelength_um(self) -> float:
        return self.wavelength_nm * 1e-3

    @property
    def sparrow_spot_um(self) -> float:
        """Smallest resolvable spot at the MLA plane, o = 0.47 lambda M / NA (Discussion)."""
        o = self.objective
        return SPARROW_FACTOR * self.wavelength_um * o.magnification / o.numerical_aperture

    @property
    def directions(self) -> float:
        """Directions per lenslet D: m / o, or m / p when the pixel pitch exceeds the spot."""
        m = self.microlens_array.pitch_um
        return m / max(self.sparrow_spot_um, self.device.pixel_pitch_um)

    @property
    def lenslet_pitch_px(self) -> float:
        """Nominal lenslet pitch on the device, m / p (pixels)."""
        return self.microlens_array.pitch_um / self.device.pixel_pitch_um

    @property
    def lateral_sample_spacing_um(self) -> float:
        """Lateral size of one lenslet in the sample, d = m / M."""
        return self.microlens_array.pitch_um / self.objective.magnification

    def depth_of_field_um(self, directions: float | None = None) -> float:
        """Axial depth of field S = (2 + D) lambda n / (2 NA^2)."""
        d = self.directions if directions is None else float(directions)
        o = self.objective
        return (2.0 + d) * self.wavelength_um * o.immersion_index / (2.0 * o.numerical_aperture**2)

    def focusable_range_um(self, directions: float | None = None) -> float:
        """Focusable range F = (2 + D^2) lambda n / (2 NA^2)."""
        d = self.directions if directions is None else float(directions)
        o = self.objective
        return (2.0 + d * d) * self.wavelength_um * o.immersion_index / (2.0 * o.numerical_aperture**2)

    def default_depths_um(self) -> np.ndarray:
        """Plane depths at spacing S covering the focusable range F, centred on z = 0."""
        spacing = self.depth_of_field_um()
        half = 0.5 * self.focusable_range_um()
        k = int(math.floor(half / spacing + 1e-9))
        return np.arange(-k, k + 1, dtype=np.float64) * spacing

    def sampling(self) -> SideSampling:
        """All derived sampling quantities of this side."""
        o = self.objective
        m = self.microlens_array.pitch_um
        p = self.device.pixel_pitch_um
        spot = self.sparrow_spot_um
        objective_f_number = o.magnification / (2.0 * o.numerical_aperture)
        return SideSampling(
            sparrow_spot_um=spot,
            pixels_per_lenslet=m / p,
            resolvable_directions=m / spot,
            directions=self.directions,
            directions_limited_by="pixel pitch p" if p > spot else "diffraction (spot o)",
            depth_of_field_um=self.depth_of_field_um(),
            focusable_range_um=self.focusable_range_um(),
            lateral_sample_spacing_um=self.lateral_sample_spacing_um,
            field_of_view_um=(self.device.width_um / o.magnification, self.device.height_um / o.magnification),
            lenslets=(int(self.device.width_um // m), int(self.device.height_um // m)),
            objective_f_number=objective_f_number,
            microlens_f_number=self.microlens_array.f_number,
            matching_microlens_focal_length_um=objective_f_number * m,
        )

    def ray_direction_sines(self, n_directions: int) -> np.ndarray:
        """``sin(theta)`` of the ``n_directions`` ray directions across one lenslet (see DESIGN)."""
        from napari_vlfe.core.optics.rays import ray_direction_sines

        return ray_direction_sines(n_directions, self.objective.numerical_aperture, self.objective.immersion_index)

    def ray_slopes(self, n_v: int, n_u: int) -> tuple[np.ndarray, np.ndarray]:
        """(slope_y, slope_x) of the V x U directions: lateral shift per um of depth (DESIGN.md,
        the 2D sine condition; 0 outside the pupil)."""
        from napari_vlfe.core.optics.rays import ray_slopes

        return ray_slopes(n_v, n_u, self.objective.numerical_aperture, self.objective.immersion_index)


@dataclass(frozen=True)
class OpticalSetup:
    """Both sides of a light-field excitation microscope.

    Parameters
    ----------
    imaging : OpticalSide
        MLA1 + camera + emission wavelength.
    illumination : OpticalSide or None
        MLA2 + DMD + excitation wavelength; None for an imaging-only set-up.
    description : str
        Free text (sample, who recorded it, credit).
    """

    imaging: OpticalSide
    illumination: OpticalSide | None = None
    description: str = ""
    extra: dict = field(default_factory=dict, compare=False)

    def sides(self) -> list[OpticalSide]:
        return [s for s in (self.imaging, self.illumination) if s is not None]
