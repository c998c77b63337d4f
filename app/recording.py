"""The Results tab's recording: the clip played once into a .viser file (viewable offline with
viser's player)."""
from __future__ import annotations

from typing import Callable

import viser

from .state import Tracks, UiState
from .view import SceneView

FILE_NAME = "studio_recording.viser"


def record_clip(server: viser.ViserServer, view: SceneView, ui: UiState, tracks_of: Callable[[], Tracks]) -> bytes:
    """Every frame of the clip (`tracks_of()`, read under ui.lock) drawn into the server's scene
    serializer, one 1/fps sleep each; the bytes of the .viser file. Holds ui.lock throughout, so the
    main loop draws nothing in between; afterwards the view goes back to ui.frame."""
    ser = server.get_scene_serializer()
    with ui.lock:
        tr = tracks_of()
        frame0 = ui.frame
        for t in range(tr.n_frames):
            ui.frame = t
            view.show_frame(tr, ui, None)
            ser.insert_sleep(1.0 / max(ui.fps, 1.0))
        ui.frame = frame0
        ui.frame_dirty = True
    return ser.serialize()
