"""Commands on recordings: ``inspect``, ``analyze``, ``convert``."""

from __future__ import annotations

import sys

import click

from hhcctl.cli import text
from hhcctl.cli.options import (echo_json, harmonics_option, json_option, rev_range_option,
                                settle_option, signals_option)
from hhcctl.cli.progress import progress
from hhcctl.errors import HhcctlError

__all__ = ["inspect_cmd", "analyze_cmd", "convert_cmd"]


def _inspect_doc(rec) -> dict:
    d = rec.damage
    h = rec.header
    return {
        "file": rec.path,
        "format": h.get("format"),
        "version": h.get("version"),
        "test_point": rec.test_point,
        "start_utc": rec.start_utc,
        "samples_per_rev": rec.samples_per_rev,
        "rotor": h.get("rotor"),
        "channels": rec.channel_names,
        "channel_table": [{"name": c.name, "unit": c.unit, "scale": c.scale, "offset": c.offset,
                           "kind": c.kind, **c.meta} for c in rec.channels],
        "balance_calibration": rec.calibration is not None,
        "controls": rec.controls,
        "revolutions": rec.n_revolutions,
        "rev_index_range": ([int(rec.rev_index[0]), int(rec.rev_index[-1])]
                            if rec.n_revolutions else None),
        "duration_s": float(rec.period_ns.astype(float).sum() / 1e9),
        "damaged_blocks": d.damaged_blocks,
        "lost_bytes": d.lost_bytes,
        "lost_regions": d.lost_regions,
        "lost_revolutions": d.lost_revolutions,
        "truncated": d.truncated,
        "truncated_bytes": d.truncated_bytes,
        "gaps": d.gaps,
        "dropped_revolutions": d.dropped_revolutions,
        "flagged_revolutions": d.flagged_revolutions,
        "overrange_revolutions": d.overrange_revolutions,
        "damage": d.summary(),
    }


@click.command("inspect")
@click.argument("file", type=click.Path(dir_okay=False))
@json_option
def inspect_cmd(file, as_json):
    """Show FILE's header summary and damage report (.tdx or .mcap); for a time-sampled
    DAQ file (MDF4/MDF3, TDMS, CSV) its channels, rates and units, the channels that look
    like a tacho and the ``hhcctl import`` command to run."""
    from hhcctl.formats.opening import TIME_SAMPLED, open_recording, sniff_format

    if sniff_format(file) in TIME_SAMPLED:
        _inspect_time_source(file, as_json)
        return
    doc = _inspect_doc(open_recording(file))
    if as_json:
        echo_json(doc)
        return
    click.echo(f"{doc['file']}: test point {doc['test_point'] or '-'}, started {doc['start_utc']}")
    rotor = doc["rotor"] or {}
    click.echo(f"  rotor: {rotor.get('blades')} blades, {rotor.get('nominal_hz')} Hz nominal; "
               f"{doc['samples_per_rev']} samples/rev")
    click.echo(f"  channels ({len(doc['channels'])}): {', '.join(doc['channels'])}")
    click.echo(f"  balance calibration: {'yes' if doc['balance_calibration'] else 'no'}")
    click.echo(f"  revolutions: {doc['revolutions']} intact, {doc['duration_s']:.2f} s")
    click.echo(f"  damage: {doc['damage']}")
    if doc["flagged_revolutions"]:
        shown = ", ".join(map(str, doc["flagged_revolutions"][:20]))
        more = " ..." if len(doc["flagged_revolutions"]) > 20 else ""
        click.echo(f"  flagged rev_index: {shown}{more}")


def _inspect_time_source(file, as_json) -> None:
    from hhcctl.formats.daq.summary import summarize

    summ = summarize(file)
    if as_json:
        echo_json(summ.to_json())
        return
    click.echo(f"{summ.path}: {summ.format} sampled in time, started {summ.start_utc or '-'}; "
               "not yet on the rotor azimuth")
    click.echo(f"  {'channel':<24}{'unit':<8}{'rate Hz':>12}{'samples':>12}{'s':>10}")
    for c in summ.channels:
        rate = f"{c.rate_hz:.6g}" if c.rate_hz else "-"
        dur = f"{c.duration_s:.2f}" if c.duration_s is not None else "-"
        mark = "  tacho?" if c.tacho_like else ""
        click.echo(f"  {c.name:<24}{c.unit or '-':<8}{rate:>12}{c.samples:>12}{dur:>10}{mark}")
    looks = ", ".join(summ.tacho_candidates) or "none"
    click.echo(f"  looks like a tacho: {looks}")
    click.echo(f"  to import: {summ.command}")


@click.command("analyze")
@click.argument("files", nargs=-1, required=True, type=click.Path(dir_okay=False))
@harmonics_option(default="0-5")
@signals_option()
@click.option("--hub", is_flag=True, help="Add hub loads Fx, Fy, Fz, Mx, My via the balance calibration.")
@rev_range_option
@settle_option
@json_option
def analyze_cmd(files, harmonics, signals, hub, rev_range, settle, as_json):
    """Harmonic analysis (n/rev coefficients, window statistics, steady verdict) of FILES.

    A file that cannot be read is reported on stderr and the others are still analysed;
    the exit code is then 2.
    """
    from hhcctl.pipelines.analysis import analyze

    results, errors = [], []
    many = len(files) > 1
    label = f"analysing {len(files)} recordings" if many else f"analysing {files[0]}"
    with progress(label, "files" if many else "revs", as_json=as_json) as bar:
        for i, f in enumerate(files):
            # One file: revolutions of that file; several: files done (+ the current share).
            each = (lambda d, t, i=i: bar(i + d / max(t, 1), len(files))) if many else bar
            try:
                results.append(analyze(f, harmonics=harmonics, signals=signals, hub=hub,
                                       revs=rev_range, settle=settle, on_progress=each))
            except HhcctlError as exc:
                errors.append((f, exc))
                click.echo(f"hhcctl: error: {exc}", err=True)
    if as_json:
        doc = {"recordings": [r.to_json() for r in results]}
        if errors:
            doc["errors"] = [{"file": str(f), "error": str(e)} for f, e in errors]
        echo_json(doc)
    else:
        for r in results:
            click.echo(text.format_analysis(r))
    if errors:
        sys.exit(max(e.exit_code for _, e in errors))


@click.command("convert")
@click.argument("file", type=click.Path())
@click.option("-o", "--output", required=True, type=click.Path(dir_okay=False),
              help="The MCAP archive to write.")
@click.option("--compression", type=click.Choice(["zstd", "lz4", "none"]), default=None,
              help="Chunk compression [default: zstd; lz4 for a work folder, as run.mcap].")
@harmonics_option(default="0-8", help="Orders on /balance/harmonics, e.g. 0-8 or 1,4.")
@click.option("--chunk-size", type=click.IntRange(1024, 1 << 30), default=1 << 20, show_default=True,
              help="Uncompressed bytes per MCAP chunk.")
@json_option
def convert_cmd(file, output, compression, harmonics, chunk_size, as_json):
    """Convert FILE (.tdx or .mcap) to an MCAP archive with CRCs on (see docs/mcap.md).

    FILE may be a loop's work folder: its run timeline is written, the file ``run.mcap``
    the run wrote as it went (docs/live.md).
    """
    import dataclasses
    import os

    from hhcctl import __version__

    if os.path.isdir(file):
        from hhcctl.live.timeline import convert_workfolder

        res = convert_workfolder(file, output, compression=compression or "lz4",
                                 producer=f"hhcctl {__version__}")
        if as_json:
            echo_json(res.to_json())
            return
        click.echo(f"{res.path}: {res.entries} journal entries, {res.messages} messages")
        for fault in res.faults:
            click.echo(f"  not shown: {fault}", err=True)
        return
    compression = compression or "zstd"
    from hhcctl.formats.mcap import HarmonicsTopic, write_mcap
    from hhcctl.pipelines.harmonics import block_coefficients

    topic = HarmonicsTopic(harmonics, block_coefficients)
    with progress(f"converting {file}", "revs", as_json=as_json) as bar:
        res = write_mcap(file, output, compression=compression, harmonics=topic,
                         chunk_size=chunk_size, producer=f"hhcctl {__version__}",
                         on_progress=bar)
    if as_json:
        echo_json({**dataclasses.asdict(res), "ratio": res.ratio})
        return
    click.echo(f"{res.path}: {res.revolutions} revolutions, {res.chunks} chunks, {res.compression}, "
               f"{res.bytes_written} bytes ({res.ratio:.2f} x source)")
