"""One user-error base: every error a user can fix is a UserError, and the CLI prints it as one line."""

import pytest

from distillpose_jax.workdir import WorkdirError
from distillpose_jax.cli.common import run
from distillpose_jax.config import ConfigError
from distillpose_jax.convert import WeightImportError
from distillpose_jax.data.sevenscenes import DatasetError
from distillpose_jax.infra.errors import UserError
from distillpose_jax.inference import LocalizeError
from distillpose_jax.infra.parallel import DistributedSetupError


@pytest.mark.parametrize("cls", [ConfigError, WorkdirError, DatasetError, LocalizeError, WeightImportError,
                                 DistributedSetupError])
def test_every_user_error_is_one_line_from_the_cli(cls, capsys):
    assert issubclass(cls, UserError)

    def main(argv):
        raise cls("x.json: the problem")

    with pytest.raises(SystemExit) as e:
        run(main)
    assert e.value.code == 2 and capsys.readouterr().err == "error: x.json: the problem\n"


def test_a_bug_keeps_its_traceback():
    def main(argv):
        raise ValueError("a bug")

    with pytest.raises(ValueError, match="a bug"):
        run(main)
