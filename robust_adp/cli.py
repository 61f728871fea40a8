"""The `robust-adp` command line: run one config, reproduce the thesis."""

import os
import sys
from pathlib import Path

import click


def _setup_jax() -> None:
    import jax

    jax.config.update("jax_enable_x64", True)
    cache = os.environ.get("ROBUST_ADP_CACHE", str(Path.home() / ".cache" / "robust-adp" / "jax"))
    if cache:
        jax.config.update("jax_compilation_cache_dir", cache)
        jax.config.update("jax_persistent_cache_min_compile_time_secs", 1.0)


def _fail(message: str) -> None:
    click.echo(f"error: {message}", err=True)
    sys.exit(2)


def _default_configs() -> Path:
    here = Path.cwd() / "configs"
    if here.is_dir():
        return here
    return Path(__file__).resolve().parent.parent / "configs"


@click.group()
@click.version_option(package_name="robust-adp")
def main() -> None:
    """Robust adaptive dynamic programming on JAX: simulate, reproduce, sweep."""


@main.command()
@click.argument("config", type=click.Path(dir_okay=False))
@click.option(
    "--set",
    "overrides",
    multiple=True,
    metavar="KEY=VALUE",
    help="Override a config value, e.g. --set sim.t1=60 (repeatable).",
)
@click.option(
    "--out",
    "out_dir",
    type=click.Path(file_okay=False),
    default=None,
    help="Run directory (default runs/<config name>).",
)
@click.option("--no-figures", is_flag=True, help="Skip the PNG figures.")
@click.option("--quiet", is_flag=True, help="No progress output.")
def run(config, overrides, out_dir, no_figures, quiet):
    """Simulate one study CONFIG and write its run directory."""
    from .config import ConfigError, load_config

    try:
        study = load_config(config, overrides)
    except ConfigError as error:
        _fail(str(error))
    _setup_jax()
    from ._run import run_config, write_run

    out = Path(out_dir) if out_dir else Path("runs") / Path(config).stem
    if not quiet:
        click.echo(f"simulating {config}: {study.sim.t1 - study.sim.t0:g} s ...")
    result = run_config(study, progress=not quiet)
    write_run(result, out, figures=not no_figures)
    m = result.metrics
    line = f"status {m['status']}  RMSE {m['rmse']:.5g}  E_T {m['energy']:.5g}"
    if "critic_weight_error" in m:
        line += (
            f"  CE critic {m['critic_weight_error']:.4g}  CE actor {m['actor_weight_error']:.4g}"
        )
    click.echo(line)
    click.echo(f"wrote {out} ({m['wall_time_s']:.1f} s)")
    if m["status"] != "ok":
        sys.exit(1)


@main.command()
@click.option(
    "--configs",
    "config_dir",
    type=click.Path(file_okay=False),
    default=None,
    help="Directory of the thesis configs (default ./configs or the shipped ones).",
)
@click.option(
    "--out",
    "out_dir",
    type=click.Path(file_okay=False),
    default="runs/reproduce",
    help="Output directory.",
)
@click.option("--quiet", is_flag=True, help="No progress output.")
def reproduce(config_dir, out_dir, quiet):
    """Run the thesis's studies and print the side-by-side table."""
    from .config import ConfigError

    _setup_jax()
    from ._reproduce import reproduce as run_all

    try:
        run_all(
            Path(config_dir) if config_dir else _default_configs(),
            Path(out_dir),
            progress=not quiet,
            echo=click.echo,
        )
    except ConfigError as error:
        _fail(str(error))
    click.echo(f"wrote {out_dir}/table.txt")


if __name__ == "__main__":
    main()
