"""``uq4r list`` / ``describe`` / ``config`` / ``conformance``: roles, plugins, JSON, --help on each sub-command."""

from __future__ import annotations

import json
import re
from pathlib import Path

import pytest

from uq4r.cli import SUBCOMMANDS, main

PLUGINS = Path(__file__).resolve().parent / "plugins"


def test_list_a_role_shows_that_roles_components_not_a_name_glob(capsys):
    assert main(["list", "heads"]) == 0
    out = capsys.readouterr().out
    names = [line.split()[0] for line in out.strip().splitlines()]
    assert {"flow", "depth", "mlp", "camera", "dense_depth"} <= set(names)
    assert "dir_mag" not in names and "flow_direction" not in names  # other roles stay out
    assert "Scene flow from q_c" in out  # one-line descriptions
    assert main(["list", "flow*"]) == 0  # any other word is a glob over every role
    out = capsys.readouterr().out
    assert "heads: flow, flow_depth_cue" in out and "losses: flow_direction" in out and "backbones" not in out


def test_list_metrics_shows_every_reported_key(capsys):
    from uq4r.eval.scoring import CAMERA_KEYS, TRACK_KEYS

    assert main(["list", "metrics", "--json"]) == 0
    table = json.loads(capsys.readouterr().out)
    assert set(TRACK_KEYS) | set(CAMERA_KEYS) <= set(table["metrics"])  # every reported key is listed
    assert "higher is better" in table["metrics"]["flow_tau"] and "lower is better" in table["metrics"]["flow_epe"]


def test_list_loads_imports_and_prints_json(capsys, monkeypatch):
    monkeypatch.syspath_prepend(str(PLUGINS))
    assert main(["list", "heads", "--imports", "uq4r_test_plugin", "--json"]) == 0
    table = json.loads(capsys.readouterr().out)
    assert list(table) == ["heads"] and "test_plugin_motion_energy" in table["heads"]
    assert main(["list", "--json"]) == 0
    full = json.loads(capsys.readouterr().out)
    assert "configs" in full and "quickstart" in full["configs"] and "test_plugin_static_energy" in full["losses"]


def test_list_with_a_missing_import_is_one_line_exit_2(capsys, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    assert main(["list", "--imports", "no_such_plugin_mod"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "'no_such_plugin_mod'" in err[0] and str(tmp_path) in err[0]
    assert "PYTHONPATH" in err[0] and "current folder" in err[0]


def test_list_help_prints_the_real_roles(capsys):
    with pytest.raises(SystemExit) as done:
        main(["list", "--help"])
    out = capsys.readouterr().out
    assert done.value.code == 0
    assert "heads" in out and "flow_params" in out and "metrics" in out and "--imports" in out and "--json" in out


@pytest.mark.parametrize("cmd", sorted(SUBCOMMANDS))
def test_help_works_on_every_subcommand(cmd, capsys):
    """`uq4r <cmd> --help` prints its usage and exits 0 (it used to fail on config and list)."""
    with pytest.raises(SystemExit) as done:
        main([cmd, "--help"])
    out = capsys.readouterr().out
    assert done.value.code in (0, None)
    assert f"usage: uq4r {cmd}" in out


def test_config_help_and_a_missing_config(capsys):
    with pytest.raises(SystemExit) as done:
        main(["config", "--help"])
    assert done.value.code == 0 and "overrides" in capsys.readouterr().out
    assert main(["config", "no_such_config_xyz"]) == 2
    assert "neither a file nor a shipped config" in capsys.readouterr().err


def test_describe_prints_arguments_inputs_and_outputs(capsys):
    assert main(["describe", "flow"]) == 0
    out = capsys.readouterr().out
    assert "flow (heads: uq4r.heads.flow.FlowHead)" in out
    assert "param = 'dir_mag'" in out and "hidden = 64" in out and "dim (required)" in out
    assert "flow_dir: (B, Q, 3)" in out and "flow_raw: (B, Q, 4)" in out
    assert main(["describe", "flow_direction", "--json"]) == 0
    card = json.loads(capsys.readouterr().out)
    assert card["role"] == "losses" and card["arguments"]["lambda_stat"] == 1.0
    assert "raw['flow_dir']" in card["inputs"] and "batch['dynamic']" in card["inputs"]
    assert main(["describe", "flwo"]) == 2
    assert "did you mean 'flow'" in capsys.readouterr().err


def test_describe_a_plugin_loss_names_the_head_it_needs(capsys, monkeypatch):
    monkeypatch.syspath_prepend(str(PLUGINS))
    assert main(["describe", "test_plugin_static_energy", "--imports", "uq4r_test_plugin", "--json"]) == 0
    card = json.loads(capsys.readouterr().out)
    assert card["inputs"]["raw['motion_energy']"].startswith("(B, Q), from head 'energy'")
    assert main(["describe", "test_plugin_energy_gap", "--imports", "uq4r_test_plugin", "--json"]) == 0
    card = json.loads(capsys.readouterr().out)
    assert card["role"] == "metrics" and card["outputs"] == {"test_plugin_energy_gap": "higher is better"}


def test_list_loads_uq4r_plugins_entry_points(tmp_path, capsys, monkeypatch):
    """A package advertising a module in the 'uq4r.plugins' group shows up in `uq4r list` without --imports."""
    import uq4r

    (tmp_path / "ep_list_plugin_mod.py").write_text(
        "from uq4r.registry import METRICS\n"
        "from uq4r.eval.directions import Metric\n"
        "@METRICS.register('ep_listed_metric')\n"
        "class Listed(Metric):\n"
        "    '''An entry-point metric.'''\n"
        "    higher_is_better = False\n"
    )
    dist = tmp_path / "ep_list_plugin-0.1.dist-info"
    dist.mkdir()
    (dist / "METADATA").write_text("Metadata-Version: 2.1\nName: ep-list-plugin\nVersion: 0.1\n")
    (dist / "entry_points.txt").write_text("[uq4r.plugins]\nlisted = ep_list_plugin_mod\n")
    monkeypatch.syspath_prepend(str(tmp_path))
    monkeypatch.setattr(uq4r.registry, "_ENTRY_POINTS_LOADED", False)
    monkeypatch.setattr(uq4r.METRICS, "_entries", dict(uq4r.METRICS._entries))  # the metric leaves with the test
    assert main(["list", "metrics"]) == 0
    assert re.search(r"^ep_listed_metric +An entry-point metric\.$", capsys.readouterr().out, re.M)
