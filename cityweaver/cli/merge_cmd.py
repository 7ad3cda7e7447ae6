"""``cityweaver merge``: a cluster job's shards joined into one CityJSON / CityJSONSeq."""

from __future__ import annotations

import sys

import click

from cityweaver.cli.common import EXIT_INVALID, EXIT_OK, handle_errors, quiet_option
from cityweaver.cluster.merge import merge as merge_job
from cityweaver.io.atomic import refuse_input_as_output


@click.command("merge")
@click.argument("out_dir", metavar="OUT_DIR", type=click.Path(file_okay=False))
@click.option("-o", "--output", default=None, metavar="FILE",
              help="CityJSON file to write (atomically); stdout when omitted.")
@click.option("--seq", is_flag=True, help="Write CityJSONSeq (one building per line).")
@quiet_option("No summary or warnings on stderr.")
@handle_errors
def merge(out_dir: str, output: str | None, seq: bool, quiet: bool) -> None:
    """Join the shards of a cluster job (OUT_DIR of --cluster) into one CityJSON file.

    Units are joined in input order, every building once, with one transform and unique
    ids, as a single-process run over the same inputs writes them. Units that are not done
    (failed, or not yet run) are named and left out, with exit code 1.

    \b
    Examples:
      cityweaver import zips/ --cluster local:4 -o job/ && cityweaver merge job -o city.city.json
      cityweaver merge job --seq | cjio --suppress_msg stdin save city.city.json
    """
    refuse_input_as_output([], [output])
    result = merge_job(out_dir, output, seq=seq)
    if not quiet:
        for name, why in result.missing:
            click.echo(f"cityweaver: warning: unit {name} not merged ({why})", err=True)
        click.echo(f"cityweaver merge: {result.buildings} buildings from {len(result.units)} "
                   f"units" + (f", {len(result.missing)} units missing" if result.missing
                               else ""), err=True)
    sys.exit(EXIT_INVALID if result.missing else EXIT_OK)
