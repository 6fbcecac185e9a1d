from pathlib import Path

import pytest

DATA = Path(__file__).parent / "data"


@pytest.fixture
def data_dir() -> Path:
    return DATA


# The CLI's tests run with numpy's RuntimeWarnings as errors (issue 26): an overflow or an
# invalid value reaching the user's terminal is a reader that let an implausible value through.
CLI_TESTS = {"test_cli_help.py", "test_calibrate_cli.py", "test_fuzz_cli.py",
             "test_fuzz_regressions.py", "test_inspect.py", "test_record_cli.py",
             "test_harden_outputs.py", "test_harden_signals.py", "test_readme_examples.py",
             "test_output_fifo.py", "test_fuse_io.py"}


def pytest_collection_modifyitems(items):
    for item in items:
        if item.path.name in CLI_TESTS:
            item.add_marker(pytest.mark.filterwarnings("error::RuntimeWarning"))
