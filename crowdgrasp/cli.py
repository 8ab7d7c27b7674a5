"""The ``crowdgrasp`` command line.

Subcommands live next to the code they drive (backend/, worker/, robot_bridge/) and are imported
only when invoked, so ``crowdgrasp users create`` never pays for Open3D or pybullet.
"""

from __future__ import annotations

import importlib
import logging
import sys

import click


class LazyGroup(click.Group):
    """A click group whose subcommands are ``"module:attribute"`` strings, imported on use."""

    def __init__(self, *args: object, lazy_subcommands: dict[str, str] | None = None, **kwargs: object) -> None:
        super().__init__(*args, **kwargs)  # type: ignore[arg-type]
        self.lazy_subcommands = lazy_subcommands or {}

    def list_commands(self, ctx: click.Context) -> list[str]:
        return sorted(set(super().list_commands(ctx)) | set(self.lazy_subcommands))

    def get_command(self, ctx: click.Context, cmd_name: str) -> click.Command | None:
        if cmd_name in self.lazy_subcommands:
            module_name, attribute = self.lazy_subcommands[cmd_name].split(":")
            try:
                module = importlib.import_module(module_name)
            except ModuleNotFoundError as exc:
                raise click.ClickException(f"'{cmd_name}' is not available in this install: {exc}") from exc
            return getattr(module, attribute)
        return super().get_command(ctx, cmd_name)


@click.group(
    cls=LazyGroup,
    lazy_subcommands={
        "serve": "backend.cli:serve",
        "users": "backend.cli:users",
        "worker": "backend.cli:worker",
        "db": "backend.cli:db",
        "health": "backend.cli:health",
        "dataset": "crowdgrasp.cli:dataset",
        "models": "worker.platform_cli:models",
        "recognize": "worker.platform_cli:recognize",
        "evaluate": "worker.cli:evaluate",
        "grasp-eval": "bench.grasp_eval.cli:grasp_eval_command",
        "bridge": "robot_bridge.cli:bridge",
        "sim": "robot_bridge.sim_ros2.cli:sim",
        "backup": "backend.backup_cli:backup",
        "study": "crowdgrasp.study.cli:study",
    },
)
@click.option("-v", "--verbose", is_flag=True, help="Log debug messages.")
def main(verbose: bool) -> None:
    """CrowdGrasp: crowdsourced object-recognition and grasp databases."""
    logging.basicConfig(
        level=logging.DEBUG if verbose else logging.INFO,
        format="%(asctime)s %(levelname)s %(name)s: %(message)s",
        stream=sys.stderr,
    )
    if not verbose:  # every command brings its database up to date; say so only when asked
        logging.getLogger("alembic").setLevel(logging.WARNING)


@main.group(
    cls=LazyGroup,
    lazy_subcommands={
        "import": "backend.cli:dataset_import",
        "export": "backend.cli:dataset_export",
        "render": "worker.cli:render_dataset",
    },
)
def dataset() -> None:
    """Move grasp data in and out, or render a synthetic dataset."""


if __name__ == "__main__":
    main()
