"""Every focuspool command ends the same way (clients.cli_support): a user error is one line
and exit 2, a bug keeps its traceback (exit 1), --debug shows the traceback of user errors."""

import subprocess
import sys

import pytest

from clients.cli_support import EXIT_INTERRUPTED, EXIT_USAGE, run_cli

COMMANDS = ["training.collect", "training.train_cli", "training.train", "training.evaluate", "training.export",
            "training.suite", "service.cli", "clients.sim.cli", "clients.xarm.cli run", "clients.xarm.cli record"]


def test_user_errors_are_one_line_and_exit_2(capsys):
    def bad():
        raise FileNotFoundError("no such file: demos.hdf5")

    assert run_cli("prog", bad) == EXIT_USAGE
    err = capsys.readouterr().err
    assert err == "prog: error: no such file: demos.hdf5\n"
    assert run_cli("prog", bad, debug=True) == EXIT_USAGE
    err = capsys.readouterr().err
    assert "Traceback" in err and err.endswith("prog: error: no such file: demos.hdf5\n")


def test_a_bug_is_not_swallowed(capsys):
    def buggy():
        return {}["missing"]

    with pytest.raises(KeyError):
        run_cli("prog", buggy)

    def interrupted():
        raise KeyboardInterrupt

    assert run_cli("prog", interrupted) == EXIT_INTERRUPTED
    assert run_cli("prog", lambda: None) == 0 and run_cli("prog", lambda: 3) == 3


@pytest.mark.slow
@pytest.mark.parametrize("module", COMMANDS)
def test_every_command_takes_debug(module):
    out = subprocess.run([sys.executable, "-m", *module.split(), "--help"], capture_output=True, text=True,
                         timeout=120)
    assert out.returncode == 0 and "--debug" in out.stdout, out.stderr[-2000:]


@pytest.mark.slow
def test_a_real_command_reports_a_user_error_in_one_line_and_a_traceback_with_debug(tmp_path):
    args = [sys.executable, "-m", "training.train", "--data", str(tmp_path / "missing.hdf5"), "--preset", "smoke",
            "--out", str(tmp_path / "run")]
    out = subprocess.run(args, capture_output=True, text=True, timeout=120)
    assert out.returncode == 2 and "Traceback" not in out.stderr
    assert out.stderr.strip().splitlines()[-1].startswith("focuspool-train: error: data file not found")
    out = subprocess.run([*args, "--debug"], capture_output=True, text=True, timeout=120)
    assert out.returncode == 2 and "Traceback" in out.stderr and "FileNotFoundError" in out.stderr


@pytest.mark.slow
def test_python_m_training_train_loads_the_trainer_once():
    """Run as __main__, training.train used to import its CLI, which imported training.train
    again: two Trainer classes, so an isinstance check or a patch on one missed the other."""
    code = ("import runpy, sys\nsys.argv = ['training.train', '--help']\n"
            "try:\n    runpy._run_module_as_main('training.train')\nexcept SystemExit:\n    pass\n"
            "import training.train_cli as cli\n"
            "print('one Trainer:', sys.modules['__main__'].Trainer is cli.Trainer)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr[-2000:]
    assert "one Trainer: True" in out.stdout, out.stdout[-500:]
