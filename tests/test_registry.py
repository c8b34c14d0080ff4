import dataclasses
import sys
import textwrap
from pathlib import Path

import pytest
import torch

import uq4r
from uq4r.registry import HEADS, Registry, load_entry_point_plugins


def test_register_build_and_list():
    reg = Registry("widget")

    @reg.register("box", test_config={"size": 1})
    class Box:
        """A box."""

        def __init__(self, size: int = 2, colour: str = "red"):
            self.size, self.colour = size, colour

    @reg.register("ball")
    def make_ball(radius: float = 1.0):
        return ("ball", radius)

    assert reg.list() == ["ball", "box"]
    assert reg.list("b?x") == ["box"]
    assert reg.build({"name": "box", "size": 3}).size == 3
    assert reg.build("ball") == ("ball", 1.0)
    assert reg.test_config("box") == {"name": "box", "size": 1}
    assert reg.entry("box").description == "A box."


def test_unknown_name_lists_names_and_closest_match():
    with pytest.raises(KeyError) as err:
        HEADS.build({"name": "flwo", "dim": 8})
    msg = str(err.value)
    assert "Did you mean 'flow'" in msg and "depth" in msg and "mlp" in msg


def test_unknown_kwarg_names_component_and_accepted_arguments():
    with pytest.raises(TypeError) as err:
        HEADS.build({"name": "depth", "dim": 8, "hiden": 3})
    msg = str(err.value)
    assert "head 'depth'" in msg and "'hiden'" in msg and "hidden" in msg and "dim" in msg


def test_missing_name_and_duplicate_registration():
    with pytest.raises(KeyError, match="needs a 'name'"):
        HEADS.build({"dim": 3})
    reg = Registry("x")
    reg.register("a")(lambda: 1)
    with pytest.raises(KeyError, match="already registered"):
        reg.register("a")(lambda: 2)


def test_plugin_head_from_yaml_imports_alone(tmp_path, monkeypatch):
    """A head defined outside the package is found through the YAML 'imports' list only."""
    monkeypatch.syspath_prepend(str(Path(__file__).resolve().parent / "plugins"))
    sys.modules.pop("uq4r_test_plugin", None)
    cfg = tmp_path / "plugin.yaml"
    cfg.write_text(
        textwrap.dedent(
            """
            _base_: uq4r_tiny
            imports: [uq4r_test_plugin]
            model:
              heads:
                energy: {name: test_plugin_motion_energy}
            """
        )
    )
    model = uq4r.create_model(str(cfg)).eval()
    enc = model.encode(torch.rand(1, 2, 3, 28, 28))
    out = model.query(enc, torch.zeros(1, 4, 2), 0, 1)
    assert out.raw["motion_energy"].shape == (1, 4)
    assert (out.raw["motion_energy"] >= 0).all()


def test_entry_point_plugins(tmp_path, monkeypatch):
    """Modules advertised in the 'uq4r.plugins' entry-point group are imported."""
    (tmp_path / "ep_plugin_mod.py").write_text(
        "from uq4r.registry import FLOW_PARAMS\n@FLOW_PARAMS.register('ep_test_flow')\ndef make():\n    return None\n"
    )
    dist = tmp_path / "ep_plugin-0.1.dist-info"
    dist.mkdir()
    (dist / "METADATA").write_text("Metadata-Version: 2.1\nName: ep-plugin\nVersion: 0.1\n")
    (dist / "entry_points.txt").write_text("[uq4r.plugins]\nep = ep_plugin_mod\n")
    monkeypatch.syspath_prepend(str(tmp_path))
    monkeypatch.setattr(uq4r.registry, "_ENTRY_POINTS_LOADED", False)
    loaded = load_entry_point_plugins()
    assert "ep" in loaded
    assert "ep_test_flow" in uq4r.FLOW_PARAMS


def test_alias_keeps_a_renamed_name_building():
    reg = Registry("widget")

    @reg.register("cube", aliases=["box"])
    class Cube:
        """A cube."""

        def __init__(self, size: int = 1):
            self.size = size

    with pytest.warns(DeprecationWarning, match="'box' was renamed to 'cube'"):
        assert reg.build({"name": "box", "size": 3}).size == 3
    assert "box" in reg and reg.list() == ["cube"] and reg.aliases() == {"box": "cube"}
    with pytest.warns(DeprecationWarning):
        assert reg.test_config("box") == {"name": "cube"}
    with pytest.raises(KeyError, match="would hide"):
        reg.alias("cube", "cube")
    with pytest.raises(KeyError, match="already points"):
        reg.alias("box", "sphere")


def test_component_in_the_wrong_role_fails_at_build_naming_the_role():
    with pytest.raises(KeyError) as err:
        uq4r.create_model("uq4r_tiny", fusion={"name": "pixel_shuffle_pyramid"})
    msg = str(err.value)
    assert "'pixel_shuffle_pyramid' is a pyramid, not a fusion" in msg and "gated" in msg
    with pytest.raises(KeyError, match="'gated' is a fusion, not a decoder"):
        uq4r.create_model("uq4r_tiny", decoder={"name": "gated"})
    with pytest.raises(KeyError, match="'cross_attention' is a decoder, not a position embedding"):
        uq4r.create_model("uq4r_tiny", position={"name": "cross_attention"})


def test_checkpoint_naming_a_renamed_component_still_loads(tmp_path, monkeypatch):
    """Checkpoints store component names: after a rename (old name kept as an alias) they load unchanged."""
    from uq4r.factory import load_model
    from uq4r.io.checkpoint import save_model_checkpoint
    from uq4r.registry import FUSIONS

    model = uq4r.create_model("uq4r_tiny", **{"decoder.num_blocks": 1}).eval()
    path = save_model_checkpoint(model, tmp_path / "m.ckpt", model.config)
    entries = dict(FUSIONS._entries)
    entries["gated_fusion"] = dataclasses.replace(entries.pop("gated"), name="gated_fusion")
    monkeypatch.setattr(FUSIONS, "_entries", entries)  # "gated" is renamed "gated_fusion" ...
    monkeypatch.setattr(FUSIONS, "_aliases", {"gated": "gated_fusion"})  # ... and keeps its old name
    with pytest.warns(DeprecationWarning, match="'gated' was renamed to 'gated_fusion'"):
        loaded = load_model(path).eval()
    images, uv = torch.rand(1, 2, 3, 28, 28), torch.rand(1, 5, 2) * 2 - 1
    with torch.no_grad():
        a = model.query(model.encode(images), uv, 0, 1)
        b = loaded.query(loaded.encode(images), uv, 0, 1)
    torch.testing.assert_close(a.point, b.point)


def _cli(argv, capsys):
    from uq4r.cli import main

    rc = main(argv)
    return rc, capsys.readouterr().err.strip().splitlines()


def test_a_missing_plugin_is_one_line_exit_2_from_train_config_and_sweep(tmp_path, capsys, monkeypatch):
    """The line names the module, the folders searched (the YAML's among them) and the fix."""
    (tmp_path / "exp.yaml").write_text("_base_: uq4r_tiny\nimports: [missing_plugin_xyz]\n")
    (tmp_path / "spec.yaml").write_text("base: exp.yaml\naxes: {a: {x: []}}\nseeds: [0]\nmetrics: [flow_epe]\n")
    monkeypatch.chdir(tmp_path)
    for argv in (
        ["config", "exp.yaml"],
        ["train", "exp.yaml", "--dry-run"],
        ["train", "exp.yaml", "--out", str(tmp_path / "run")],
        ["sweep", "spec.yaml", "--dry-run"],
    ):
        rc, err = _cli(argv, capsys)
        assert rc == 2 and len(err) == 1, (argv, err)
        line = err[0]
        assert "cannot import plugin module 'missing_plugin_xyz'" in line and str(tmp_path) in line, line
        assert "beside the YAML file" in line and "PYTHONPATH" in line, line
    assert not (tmp_path / "run").exists()


def test_plugin_beside_its_yaml_is_found_without_pythonpath(tmp_path, monkeypatch):
    """imports: are searched in the YAML file's folder (and that folder reaches child processes via PYTHONPATH)."""
    import os

    from uq4r.config import load_config

    (tmp_path / "beside_yaml_plugin.py").write_text("FOUND = True\n")
    (tmp_path / "exp.yaml").write_text("_base_: uq4r_tiny\nimports: [beside_yaml_plugin]\n")
    monkeypatch.chdir("/")
    monkeypatch.setenv("PYTHONPATH", "")
    monkeypatch.setattr(sys, "path", list(sys.path))
    load_config(str(tmp_path / "exp.yaml"))
    assert sys.modules["beside_yaml_plugin"].FOUND
    assert str(tmp_path) in os.environ["PYTHONPATH"].split(os.pathsep)


def test_a_plugin_that_fails_inside_names_its_line(tmp_path, monkeypatch):
    from uq4r.registry import PluginImportError, import_modules

    (tmp_path / "broken_plugin_xyz.py").write_text("x = 1\nraise RuntimeError('boom')\n")
    (tmp_path / "needs_dep_xyz.py").write_text("import not_installed_dep_xyz\n")
    with pytest.raises(PluginImportError, match=r"broken_plugin_xyz.py:2: RuntimeError: boom"):
        import_modules(["broken_plugin_xyz"], search=[tmp_path])
    with pytest.raises(PluginImportError, match="needs the module 'not_installed_dep_xyz', which is not installed"):
        import_modules(["needs_dep_xyz"], search=[tmp_path])
    with pytest.raises(ImportError):  # still an ImportError for code that catches those
        import_modules(["needs_dep_xyz"])
