import json
import subprocess
import sys

import pytest
from typer.testing import CliRunner

from meter_edge.cli import app

runner = CliRunner()


def test_info_json_keys_and_values():
    r = runner.invoke(app, ["info", "--variant", "xxs", "--json"])
    assert r.exit_code == 0, r.output
    d = json.loads(r.stdout)
    assert d["variant"] == "xxs" and d["input_size"] == [192, 256] and d["output_size"] == [48, 64]
    assert d["params"] == 713_464
    assert d["macs_paper_g"] == pytest.approx(0.186, rel=2e-3)
    assert d["macs_g"] > d["macs_conv_linear_g"] == pytest.approx(0.213, abs=1e-3)
    # the paper's own table, beside our count in its convention
    assert (d["paper_table_macs_g"], d["paper_table_params_m"]) == (0.186, 0.71)


def test_info_kitti_and_layers():
    r = runner.invoke(app, ["info", "--variant", "s", "--dataset", "kitti", "--layers", "--json"])
    d = json.loads(r.stdout)
    assert d["output_size"] == [48, 160] and d["macs_paper_g"] == pytest.approx(2.432, rel=2e-3)
    assert sum(row["macs_paper"] for row in d["layers"]) / 1e9 == pytest.approx(d["macs_paper_g"], abs=1e-6)


def test_info_prints_the_exact_count_rounded_once():
    # 1,444,508,664 MACs: rounding to 4 digits first (1.4445) and then printing %.3f gave 1.444
    r = runner.invoke(app, ["info", "--variant", "xs", "--dataset", "kitti"])
    assert r.exit_code == 0, r.output
    assert "MACs (paper)     1.445 G   (paper's table: 1.444 G)" in r.stdout


def _run(*args):
    return subprocess.run([sys.executable, "-m", "meter_edge", *args], capture_output=True, text=True)


@pytest.mark.parametrize("args,msg", [
    (["info", "--variant", "xl"], "Invalid value for '--variant' / '-v': 'xl' is not one of 'xxs', 'xs', 's'."),
    (["info", "--variant", "xxs", "--input-size", "200x250"], "nearest valid"),
    (["info", "--variant", "xxs", "--input-size", "big"], "is not HxW"),
])
def test_bad_input_is_one_line_without_traceback(args, msg):
    r = _run(*args)
    assert r.returncode != 0
    assert msg in r.stderr and "Traceback" not in r.stderr


def test_human_output_and_version():
    r = _run("info", "--variant", "xxs")
    assert r.returncode == 0 and "713,464" in r.stdout and "0.186 G" in r.stdout
    assert _run("--version").stdout.startswith("meter-edge ")


@pytest.mark.parametrize("args,msg", [
    (["infer", "--sample", "--variant", "xl"], "'xl' is not one of 'xxs', 'xs', 's'"),
    (["bench", "--bogus"], "No such option: --bogus"),
])
def test_usage_errors_of_the_console_script_are_one_line(args, msg):
    r = _run(*args)
    assert r.returncode == 2
    assert r.stderr.startswith("error: ") and r.stderr.count("\n") == 1 and msg in r.stderr


def test_host_command_on_a_runtime_only_install_says_what_to_install(tmp_path):
    code = ("import sys; sys.modules['torch'] = None; sys.argv = ['meter-edge'] + sys.argv[1:]\n"
            "from meter_edge.cli import main; main()")
    r = subprocess.run([sys.executable, "-c", code, "train", "--data", str(tmp_path), "--format", "folder",
                        "--variant", "xxs"], capture_output=True, text=True)
    assert r.returncode == 2 and "Traceback" not in r.stderr
    assert r.stderr.strip() == ("error: `meter-edge train` needs torch, which is not installed: pip install "
                                "torch==2.13.0 (the CPU build; see README), then pip install 'meter-edge[torch]'")
    assert _run().returncode == 0 and "Usage: meter-edge" in _run().stdout
