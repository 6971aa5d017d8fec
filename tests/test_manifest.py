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


def test_every_manifest_menu_is_one_napari_lets_plugins_contribute_to():
    """The README's *Layers > Filter* entry had pointed at 'napari/layers/filters', an id napari does
    not know (its id is 'napari/layers/filter'): napari's own list of contributable menus decides."""
    import yaml
    from napari._app_model.constants._menus import is_menu_contributable

    manifest = yaml.safe_load((Path(napari_vlfe.__file__).parent / "napari.yaml").read_text())
    menus = manifest["contributions"].get("menus", {})
    assert menus, "the manifest contributes menus"
    for menu_id in menus:
        assert is_menu_contributable(menu_id), menu_id
