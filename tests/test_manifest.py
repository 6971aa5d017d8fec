from pathlib import Path

import napari_vlfe


def test_manifest_is_valid_and_every_command_imports():
    from npe2 import PluginManifest

    manifest = PluginManifest.from_file(Path(napari_vlfe.__file__).parent / "napari.yaml")
    manifest.validate_imports()
    assert manifest.name == "napari-vlfe"
    assert manifest.contributions.widgets


def test_manifest_is_discoverable_through_entry_point():
    from npe2 import PluginManager

    pm = PluginManager()
    pm.discover()
    assert pm.get_manifest("napari-vlfe").name == "napari-vlfe"
