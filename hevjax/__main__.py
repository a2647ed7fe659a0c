"""``python -m hevjax``: the ``hevjax`` command."""

from ._cli import run

run()
