"""Specification of jaxvs.plugins: the registration point packages plug into jaxvs through."""

import sys
import types

import pytest

from jaxvs import plugins


@pytest.fixture
def fake_module(monkeypatch):
    mod = types.ModuleType("fake_jaxvs_plugin")
    mod.plugin = lambda: plugins.Plugin(name="fake", image_detector=lambda *a, **k: "detect")
    mod.not_a_plugin = lambda: 42
    monkeypatch.setitem(sys.modules, "fake_jaxvs_plugin", mod)
    return mod


def test_the_environment_names_plugins_of_uninstalled_packages(fake_module, monkeypatch):
    monkeypatch.setattr(plugins.metadata, "entry_points", lambda group: [])  # none installed
    found = plugins.available({plugins.ENV: "fake_jaxvs_plugin:plugin"})
    assert "fake" in [p.name for p in found]
    p = plugins.provider("image_detector", {plugins.ENV: "fake_jaxvs_plugin:plugin"})
    assert p.image_detector("gear") == "detect"


def test_installed_plugins_come_first_and_each_name_once(fake_module):
    env = {plugins.ENV: "fake_jaxvs_plugin:plugin,fake_jaxvs_plugin:plugin"}
    names = [p.name for p in plugins.available(env)]
    assert names == ["keypoint_net", "fake"]


def test_the_installed_keypoint_network_provides_every_capability():
    for capability in plugins.CAPABILITIES:
        assert getattr(plugins.provider(capability), capability) is not None


def test_bad_declarations_are_errors_naming_the_entry(fake_module):
    with pytest.raises(ValueError, match="module:attribute"):
        plugins.available({plugins.ENV: "fake_jaxvs_plugin"})
    with pytest.raises(TypeError, match="not a jaxvs.plugins.Plugin"):
        plugins.available({plugins.ENV: "fake_jaxvs_plugin:not_a_plugin"})
    with pytest.raises(ValueError, match="capability must be one of"):
        plugins.provider("teleport")


def test_a_plugin_checks_its_fields_once():
    with pytest.raises(ValueError, match="name must be a non-empty str"):
        plugins.Plugin(name="")
    with pytest.raises(ValueError, match="image_detector must be callable"):
        plugins.Plugin(name="x", image_detector="not callable")
    with pytest.raises(ValueError, match="errors must be exception types"):
        plugins.Plugin(name="x", errors=(int,))


def test_no_provider_is_an_error_saying_how_to_get_one(monkeypatch):
    monkeypatch.setattr(plugins, "available", lambda environ=None: ())
    with pytest.raises(plugins.PluginUnavailable, match="no jaxvs plugin provides scene_detectors"):
        plugins.provider("scene_detectors")
