import json

import numpy as np
import pytest

from napari_vlfe.core.grid import VolumeGrid
from napari_vlfe.core.optics.beams import aperture_diffraction_sigma, beam_kernel
from napari_vlfe.core.optics.presets import paper_60x_setup
from napari_vlfe.core.optics.rays import RayBundle
from napari_vlfe.core.simulation import engine as sim
from napari_vlfe.core.simulation.engine import simulate
from napari_vlfe.core.simulation.samples import poisson_disk_points
from napari_vlfe.core.simulation.scene import Effect, Scene, Sphere, load_scene, save_scene, scene_labels


@pytest.fixture(scope="module")
def setup():
    return paper_60x_setup()


@pytest.fixture
def grid():
    return VolumeGrid.centred(np.linspace(-30, 30, 13), 30, 36, 4.0, 4.0)


def _scene(setup, grid, effects=(), objects=None, mask="S2"):
    objects = objects or [Sphere((0, 0, 0), 9, "E", 0.6), Sphere((-20, 4, 0), 8, "N", 0.6),
                          Sphere((15, -30, 40), 8, "N", 0.6)]
    return Scene(grid, objects, setup.imaging, setup.illumination, mask, list(effects))


def _forbid(monkeypatch, name):
    def boom(*args, **kwargs):
        raise AssertionError(f"{name} ran although the scene does not call for it")

    monkeypatch.setattr(sim, name, boom)


def test_geometric_scene_runs_no_other_effect(setup, grid, monkeypatch):
    for name in ("_log_transmission", "_blur_planes", "_beam_planes", "beam_sub_rays", "_rerecord", "_camera_noise"):
        _forbid(monkeypatch, name)
    result = simulate(_scene(setup, grid))
    assert set(result.timings_s) == {"mask", "geometric"}
    assert result.metrics.n_leakage_zero  # S2, geometric: N exactly dark


def test_attenuation_scene_runs_no_blur(setup, grid, monkeypatch):
    _forbid(monkeypatch, "_blur_planes")
    _forbid(monkeypatch, "_rerecord")
    result = simulate(_scene(setup, grid, ["attenuation"]))
    assert "attenuation" in result.timings_s and np.isfinite(result.illumination).all()


@pytest.mark.parametrize("effect", [
    Effect("attenuation"),
    Effect("scattering", {"extinction_per_um": 0.0, "blur_um_per_um": 0.0}),
    Effect("misalignment", {"shift_um": [0.0, 0.0], "scale": 1.0}),
])
def test_a_neutral_effect_equals_the_simpler_model(setup, grid, effect):
    neutral_objects = [Sphere((0, 0, 0), 9, "E", 1.0), Sphere((-20, 4, 0), 8, "N", 1.0)]
    plain = simulate(_scene(setup, grid, objects=neutral_objects))
    with_effect = simulate(_scene(setup, grid, [effect], objects=neutral_objects))
    assert np.allclose(with_effect.illumination, plain.illumination, rtol=1e-6)


def test_attenuation_darkens_behind_objects_and_opaque_stops_light(setup, grid):
    objects = [Sphere((10, 0, 0), 9, "E", 1.0), Sphere((-15, 0, 0), 9, "N", 0.0)]
    s1 = simulate(_scene(setup, grid, objects=objects, mask="S1"))
    opaque = simulate(_scene(setup, grid, ["attenuation"], objects=objects, mask="S1"))
    assert opaque.metrics.mean_e < s1.metrics.mean_e
    labels, _ = scene_labels(_scene(setup, grid, objects=objects))
    assert np.isfinite(opaque.illumination).all() and opaque.illumination.min() >= 0
    transparent = simulate(_scene(setup, grid, ["attenuation"], objects=[Sphere((10, 0, 0), 9, "E", 1.0),
                                                                      Sphere((-15, 0, 0), 9, "N", 1.0)], mask="S1"))
    assert transparent.metrics.mean_e == pytest.approx(s1.metrics.mean_e)


def test_diffraction_spreads_light_and_keeps_energy(setup, grid):
    """The beam spreads light (S2's N is no longer dark) but keeps what enters the pupil: the
    sub-directions of a rim pixel outside the NA carry nothing, so the light falls by the clipped
    share, computed here from the pupil written out."""
    plain = simulate(_scene(setup, grid))
    diffracted = simulate(_scene(setup, grid, ["diffraction"]))
    assert diffracted.metrics.mean_n > 0  # finite beams leak onto N: S2's contrast is finite
    side = setup.illumination
    n = RayBundle.from_side(side).n_directions
    k_max = side.objective.numerical_aperture / side.objective.immersion_index
    q = 3
    sigma_k = aperture_diffraction_sigma(side)
    # the sub-direction medians per axis, by sampling the box-Gaussian distribution independently
    rng = np.random.default_rng(0)
    draws = rng.uniform(-k_max / n, k_max / n, 400_000) + rng.normal(0, sigma_k, 400_000)
    offsets = np.quantile(draws, (np.arange(q) + 0.5) / q)
    centre = ((np.arange(n) + 0.5) / n * 2 - 1) * k_max
    k = centre[:, None] + offsets[None, :]
    kept = (k[:, None, :, None] ** 2 + k[None, :, None, :] ** 2 <= k_max**2).mean(axis=(2, 3))  # (V, U)
    lit = diffracted.mask > 0
    share = float((kept[:, :, None, None] * lit).sum() / lit.sum())
    inner = (slice(None), slice(6, -6), slice(6, -6))
    assert 0.8 < share < 1.0
    assert diffracted.illumination[inner].sum() == pytest.approx(share * plain.illumination[inner].sum(), rel=0.03)


def test_beam_kernel_is_a_box_and_gaussian_integrated_over_cells():
    """Against brute force: a fine box convolved with a fine Gaussian, summed over each cell."""
    cell, box, sigma = 0.5, 3.125, 0.7
    fine = 0.001
    x = np.arange(-12, 12 + fine / 2, fine)
    density = np.convolve((np.abs(x) <= box / 2).astype(float), np.exp(-0.5 * (x / sigma) ** 2), mode="same")
    density /= density.sum()
    kernel = beam_kernel(cell, box, sigma)
    half = kernel.size // 2
    brute = [density[np.abs(x - o * cell) < cell / 2].sum() for o in range(-half, half + 1)]
    assert kernel.sum() == pytest.approx(1.0)
    assert np.allclose(kernel, brute, atol=2e-3)
    # no Gaussian: the box's overlap with each cell, exactly
    assert np.allclose(beam_kernel(1.0, 2.0, 0.0), [0, 0.25, 0.5, 0.25, 0])


def test_oblique_beams_widen_as_their_slope_cell():
    """Outside review: under the sine condition a pixel's width in slope grows roughly as
    1/cos^3(theta): 0.21 at the centre and 1.94 at the edge for U = 9 (40x/0.95). Simulated beams of
    a central and an edge pixel widen with depth in that proportion."""
    from napari_vlfe.core.optics.sampling import MicrolensArray, Objective, OpticalSide, PixelDevice

    side = OpticalSide(Objective(40, 0.95, 1.0), MicrolensArray(125, 2631), PixelDevice(13.7, 10, 10, "dmd"), 470,
                       name="illumination")
    rays = RayBundle(side, 9, 1, 1)
    k = ((np.arange(9) + 0.5) / 9 * 2 - 1) * 0.95
    half_cell = 0.95 / 9
    width = {u: abs(np.tan(np.arcsin(k[u] + half_cell)) - np.tan(np.arcsin(k[u] - half_cell))) for u in (4, 8)}
    assert width[4] == pytest.approx(0.21, abs=0.005) and width[8] == pytest.approx(1.94, abs=0.01)
    grid = VolumeGrid((2, 1, 1600), (10.0, 400.0, 0.05), (10.0, 0.0, -20.0))  # planes z = 10, 20
    spreads = {}
    for u in (4, 8):
        mask = np.zeros(rays.shape, np.float32)
        mask[4, u, 0, 0] = 1.0  # the central row: ky = 0
        scene = Scene(grid, [], side, side, mask, [Effect("diffraction", {"directions_per_pixel": 8})],
                      labels=np.zeros(grid.shape, np.uint8))
        light = simulate(scene).illumination[:, 0, :].astype(np.float64)
        x = grid.x_um
        mean = (light * x).sum(axis=1) / light.sum(axis=1)
        spreads[u] = np.sqrt((light * (x - mean[:, None]) ** 2).sum(axis=1) / light.sum(axis=1))
    growth = {u: spreads[u][1] - spreads[u][0] for u in (4, 8)}  # per 10 um of depth
    # the edge beam widens several times faster; the far-field spread of the aperture (the same
    # for both in k, also stretched by 1/cos^3 at the edge) keeps the ratio near the cells' ratio
    assert growth[4] > 0 and 0.6 < (growth[8] / growth[4]) / (width[8] / width[4]) < 1.4


def test_camera_noise_only_on_rerecording(setup, grid):
    scene = _scene(setup, grid, [Effect("camera_noise", {"photons_per_unit": 5.0, "read_noise": 1.0})])
    result = simulate(scene, rerecord=True)
    clean = simulate(_scene(setup, grid), rerecord=True)
    assert result.raw.shape == clean.raw.shape and not np.array_equal(result.raw, clean.raw)
    assert np.array_equal(result.illumination, clean.illumination)
    assert result.fluorescence.max() > 0 and result.raw.min() >= 0


def test_spheres_crossing_the_boundary_and_overlaps(setup, grid):
    objects = [Sphere((0, 0, 0), 10, "E"), Sphere((0, 0, 5), 6, "N"), Sphere((29, 58, 70), 10, "N")]
    labels, transmission = scene_labels(_scene(setup, grid, objects=objects))
    centre = tuple(int(np.argmin(np.abs(grid.axis_um(a) - c))) for a, c in enumerate((0, 0, 5)))
    assert labels[centre] == 2  # the later sphere wins where spheres overlap
    assert labels[-1, -1, -1] == 2  # a sphere crossing the boundary keeps its inside part
    assert np.all(transmission == 1.0)


def test_no_e_and_extreme_transmissions(setup, grid):
    with pytest.warns(UserWarning, match="no E"):
        result = simulate(_scene(setup, grid, ["attenuation"], objects=[Sphere((0, 0, 0), 9, "N", 0.0)]))
    assert result.illumination.max() == 0 and result.metrics.contrast == 0.0


def test_bad_scenes(setup, grid):
    with pytest.raises(ValueError, match="unknown effect 'fog'"):
        _scene(setup, grid, ["fog"])
    with pytest.raises(ValueError, match="does not take \\['sigma'\\]"):
        _scene(setup, grid, [Effect("diffraction", {"sigma": 2})])
    with pytest.raises(ValueError, match="listed twice"):
        _scene(setup, grid, ["diffraction", "diffraction"])
    with pytest.raises(ValueError, match="empty"):
        _scene(setup, VolumeGrid((0, 4, 4), (1, 1, 1)))
    with pytest.raises(ValueError, match="transmission"):
        Sphere((0, 0, 0), 1, "E", 1.5)
    with pytest.raises(ValueError, match="cls"):
        Sphere((0, 0, 0), 1, "X")


def test_scene_json_round_trip(tmp_path, setup, grid):
    scene = _scene(setup, grid, ["attenuation", Effect("scattering", {"extinction_per_um": 0.02})])
    path = save_scene(scene, tmp_path / "scene.json")
    again = load_scene(path)
    assert again.grid == scene.grid and again.objects == scene.objects and again.effects == scene.effects
    data = json.loads(path.read_text())
    data["effects"].append({"name": "gravity"})
    (tmp_path / "bad.json").write_text(json.dumps(data))
    with pytest.raises(ValueError, match="unknown effect"):
        load_scene(tmp_path / "bad.json")


def test_poisson_disk_minimum_distance():
    points = poisson_disk_points((22.2, 263, 351), 5.1, n_points=400, seed=1)
    assert points.shape[1] == 3 and 100 < len(points) <= 400
    from scipy.spatial import cKDTree

    distance, _ = cKDTree(points).query(points, k=2)
    assert distance[:, 1].min() >= 5.1 * (1 - 1e-9)
    assert np.all(points >= 0) and np.all(points <= [22.2, 263, 351])


def test_fig6_laws_contrast_falls_and_s2_highest():
    """The paper's Fig. 6 findings on a small volume of setting (a): 5.1 um points at 0.5e-3 um^-3."""
    from napari_vlfe.core.optics.sampling import MicrolensArray, Objective, OpticalSide, PixelDevice

    objective = Objective(40, 0.95, 1.0)
    illumination = OpticalSide(objective, MicrolensArray(125, 2631), PixelDevice(13.7, 1024, 768, "dmd"), 470,
                               name="illumination")
    imaging = OpticalSide(objective, MicrolensArray(125, 2631), PixelDevice(7.4, 2048, 2048), 520)
    d = 125 / 40
    grid = VolumeGrid.centred(np.linspace(-11.1, 11.1, 8), 40, 40, d, d)
    extent = (22.2, 40 * d, 40 * d)
    points = poisson_disk_points(extent, 5.1, n_points=int(np.prod(extent) * 0.5e-3), seed=2)
    centres = points - np.array(extent) / 2
    curves = {}
    for strategy in ("S1", "S2", "S3"):
        curves[strategy] = []
        for n_e in (1, 5, 20, 50):
            objects = [Sphere(tuple(c), 2.55, "E" if i < n_e else "N") for i, c in enumerate(centres)]
            scene = Scene(grid, objects, imaging, illumination, strategy, ["diffraction"])
            curves[strategy].append(simulate(scene).metrics.contrast)
    for strategy, values in curves.items():
        assert values[-1] < values[0], strategy  # contrast falls as |E| grows
    for s1, s2, s3 in zip(curves["S1"], curves["S2"], curves["S3"]):
        assert s2 >= s3 >= s1  # S2 highest, S1 lowest


def test_rays_outside_the_na_deposit_nothing(setup, grid):
    """DESIGN.md: a ray outside the pupil carries no light, whatever the mask says."""
    rays = RayBundle.from_side(setup.illumination)
    outside = np.broadcast_to(~rays.pupil()[:, :, None, None], rays.shape).astype(np.float32)
    scene = Scene(grid, [], setup.imaging, setup.illumination, outside, [], labels=np.zeros(grid.shape, np.uint8))
    assert simulate(scene).illumination.sum() == 0
    inside = 1.0 - outside
    scene = Scene(grid, [], setup.imaging, setup.illumination, inside, [], labels=np.zeros(grid.shape, np.uint8))
    assert simulate(scene).illumination.sum() > 0


def test_wave_optics_against_the_analytic_aperture_and_the_ray_model():
    """Scalar wave optics, checked against laws: at z = 0 a pixel's light is its lenslet's aperture
    (a square of side d, blurred only by the pupil), a plane carries the share of the aperture's
    spectrum the pupil passes, and far from focus the beam is the square's Fraunhofer pattern."""
    from napari_vlfe.core.optics.sampling import MicrolensArray, Objective, OpticalSide, PixelDevice
    from napari_vlfe.core.simulation.wave import wave_illumination

    side = OpticalSide(Objective(40, 0.95, 1.0), MicrolensArray(125, 2631), PixelDevice(13.7, 10, 10, "dmd"), 470,
                       name="illumination")
    rays = RayBundle(side, 9, 1, 1)
    d = rays.lenslet_spacing_um
    mask = np.zeros(rays.shape, np.float32)
    mask[4, 4, 0, 0] = 1.0  # the central pixel: kx = ky = 0
    grid = VolumeGrid((2, 121, 121), (40.0, 0.25, 0.25), (0.0, -15.0, -15.0))  # z = 0 and 40 um
    light = wave_illumination(grid, rays, mask, directions_per_pixel=1)
    assert np.all(np.isfinite(light)) and light.min() >= 0
    # z = 0: the square aperture, its edges softened by the pupil (cut-off NA / lambda)
    profile = light[0, 60] / light[0, 60].max()
    inside = np.abs(grid.x_um) < d / 2 - 0.6
    outside = np.abs(grid.x_um) > d / 2 + 0.6
    assert profile[inside].min() > 0.6 and profile[outside].max() < 0.1
    # the central pixel's plane wave is on the axis; each plane carries the share of the square's
    # spectrum d^2 sinc^2(d fx) sinc^2(d fy) inside the pupil |f| <= NA / lambda (integrated here)
    f = np.linspace(-3, 3, 3001)
    fx, fy = np.meshgrid(f, f)
    density = (d * np.sinc(d * fx)) ** 2 * (d * np.sinc(d * fy)) ** 2 / d**2
    passed = float((density * (fx**2 + fy**2 <= (0.95 / 0.47) ** 2)).sum() * (f[1] - f[0]) ** 2)
    assert 0.9 < passed < 0.99
    assert light[0].sum() == pytest.approx(passed, rel=0.01)
    assert passed * 0.9 < light[1].sum() <= passed * 1.001  # at z = 40 um some tails leave the 30 um field
    # z = 100 um (Fresnel number (d/2)^2 / (lambda z) = 0.05): the square's Fraunhofer pattern,
    # sinc^2(d x / (lambda z)) in the main lobe
    far_grid = VolumeGrid((1, 1, 501), (1.0, 0.24, 0.24), (100.0, 0.0, -60.0))
    far = wave_illumination(far_grid, rays, mask, directions_per_pixel=1)[0, 0]
    x = far_grid.x_um
    expected = np.sinc(d * x / (0.47 * 100.0)) ** 2
    lobe = np.abs(x) < 0.47 * 100.0 / d
    assert np.abs(far / far.max() - expected)[lobe].max() < 0.06


def test_wave_optics_cannot_be_mixed_with_the_ray_model(setup, grid):
    with pytest.raises(ValueError, match="replaces the ray model"):
        simulate(_scene(setup, grid, ["wave_optics", "diffraction"]))
