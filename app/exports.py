"""The Results tab's downloads: a result in one export format, as its one file or a zip of its files."""
from __future__ import annotations

import io
import zipfile
from pathlib import Path

from diffphy_core.errors import InputError


def available_exporters() -> dict:
    """The export formats of this installation (format -> exporter), {} without diffphy_core.export."""
    try:
        from diffphy_core.export import EXPORTERS
    except ImportError:
        return {}
    return dict(EXPORTERS)


def export_download(result, fmt: str, exporters: dict, folder: Path) -> tuple[str, bytes]:
    """(file name, bytes) of `result`'s physics motion in format `fmt`, written into `folder` first
    (the project's exports/). An exporter that writes several files gives `motion_FMT.zip`."""
    if result is None:
        raise InputError(None, "there is no reconstruction to export yet.", "press Reconstruct first.")
    out = Path(folder)
    out.mkdir(exist_ok=True)
    from diffphy_core.export import SUFFIX

    # the ending `diffphy export` gives the format (MJCF: .xml, which MuJoCo's tools expect)
    paths = exporters[fmt](result, out / f"motion{SUFFIX.get(fmt, '.' + fmt)}", "physics", result.fps)
    paths = [Path(p) for p in paths]
    if len(paths) == 1:
        return paths[0].name, paths[0].read_bytes()
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w", zipfile.ZIP_DEFLATED) as z:
        for p in paths:
            z.write(p, p.name)
    return f"motion_{fmt}.zip", buf.getvalue()
