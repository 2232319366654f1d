"""Contact sheet of a dataset: a row of camera frames and a row of sonar fan images."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from sonar_mast3r.io.dataset import Dataset


def contact_sheet(
    dataset: Dataset, n_camera: int = 6, n_sonar: int = 4, width: int = 1536
) -> np.ndarray:
    """uint8 RGB image: evenly spaced camera frames on top, sonar fans below, labelled."""
    import cv2

    from sonar_mast3r.sim.sonar import polar_to_fan

    rows = []
    if dataset.optical is not None and dataset.optical.frames:
        fr = dataset.optical.frames
        idx = np.linspace(0, len(fr) - 1, min(n_camera, len(fr))).round().astype(int)
        rows.append(_labelled_row([fr[i].image for i in idx], idx, "cam", width))
    if dataset.acoustic is not None and dataset.acoustic.frames:
        fr = dataset.acoustic.frames
        g = dataset.acoustic.geometry
        idx = np.linspace(0, len(fr) - 1, min(n_sonar, len(fr))).round().astype(int)
        fans = []
        for i in idx:
            img = fr[i].image
            fan = polar_to_fan(img, g) if g.layout == "polar" else img
            fans.append(np.repeat(np.asarray(fan, np.uint8)[..., None], 3, -1))
        rows.append(_labelled_row(fans, idx, "sonar", width))
    if not rows:
        return np.zeros((32, width, 3), np.uint8)
    W = max(r.shape[1] for r in rows)
    rows = [np.pad(r, ((0, 0), (0, W - r.shape[1]), (0, 0))) for r in rows]
    sheet = np.concatenate(rows, 0)
    ntu = dataset.metadata.get("ntu")
    label = f"{dataset.name}" + (f"  {ntu:g} NTU" if isinstance(ntu, int | float) else "")
    cv2.putText(
        sheet,
        label,
        (6, sheet.shape[0] - 8),
        cv2.FONT_HERSHEY_SIMPLEX,
        0.6,
        (255, 255, 255),
        1,
        cv2.LINE_AA,
    )
    return sheet


def write_contact_sheet(dataset: Dataset, path: str | Path, **kwargs) -> Path:
    """Write :func:`contact_sheet` as a PNG atomically."""
    import cv2

    from sonar_mast3r.io.atomic import write_bytes

    _ok, buf = cv2.imencode(".png", contact_sheet(dataset, **kwargs)[..., ::-1])
    path = Path(path)
    write_bytes(path, buf.tobytes())
    return path


def _labelled_row(tiles: list[np.ndarray], idx: np.ndarray, label: str, width: int) -> np.ndarray:
    """Resize RGB tiles to one row ``width`` wide, each captioned ``"{label} {frame index}"``."""
    import cv2

    w = width // len(tiles)
    h = round(w * tiles[0].shape[0] / tiles[0].shape[1])
    row = np.concatenate([cv2.resize(t, (w, h), interpolation=cv2.INTER_AREA) for t in tiles], 1)
    for k, i in enumerate(idx):
        cv2.putText(
            row,
            f"{label} {i}",
            (k * w + 6, 18),
            cv2.FONT_HERSHEY_SIMPLEX,
            0.5,
            (255, 255, 0),
            1,
            cv2.LINE_AA,
        )
    return row
