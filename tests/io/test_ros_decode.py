"""Decoders of single ROS messages: camera models, encodings, sonar layouts, fuzzed fields."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from sonar_mast3r.errors import RecordingError
from sonar_mast3r.io.camera import FisheyeCamera, PinholeCamera
from sonar_mast3r.io.ros import messages as m

NS = SimpleNamespace  # a stand-in for a deserialised message


def _info(model="plumb_bob", D=(0.0,) * 5, K=(100.0, 0, 31.5, 0, 90.0, 23.5, 0, 0, 1), **kw):
    roi = NS(x_offset=0, y_offset=0, width=0, height=0, do_rectify=False)
    base = dict(
        width=64,
        height=48,
        distortion_model=model,
        d=np.array(D),
        k=np.array(K),
        binning_x=0,
        binning_y=0,
        roi=roi,
    )
    base.update(kw)
    return NS(**base)


def test_camera_models():
    cal = m.camera_from_info(_info(), "x")
    assert cal.camera == PinholeCamera(64, 48, 100.0, 90.0, 31.5, 23.5) and cal.maps is None
    fish = m.camera_from_info(_info("equidistant", D=(0.1, 0.2, 0.3, 0.4)), "x").camera
    assert isinstance(fish, FisheyeCamera) and fish.k == (0.1, 0.2, 0.3, 0.4)
    binned = m.camera_from_info(_info(binning_x=2, binning_y=2), "x").camera
    assert binned == PinholeCamera(64, 48, 100.0, 90.0, 31.5, 23.5).scaled(32, 24)
    ros1 = NS(**{k.upper() if k in "dk" else k: v for k, v in vars(_info()).items()})
    assert m.camera_from_info(ros1, "x").camera.fx == 100.0


@pytest.mark.parametrize(
    ("info", "match"),
    [
        (_info(K=(0.0,) * 9), "uncalibrated"),
        (_info("weird_model"), "unsupported distortion model"),
        (_info(D=(np.nan, 0, 0, 0, 0)), "NaN"),
        (_info(width=0), "invalid CameraInfo size"),
    ],
)
def test_camera_info_errors(info, match):
    with pytest.raises(RecordingError, match=match):
        m.camera_from_info(info, "x")


def _img(encoding, data, h=2, w=3, step=None):
    return NS(encoding=encoding, height=h, width=w, step=step or w * 3, data=np.asarray(data))


def test_image_encodings_and_errors():
    rgb = np.arange(18, dtype=np.uint8).reshape(2, 3, 3)
    np.testing.assert_array_equal(m.decode_image(_img("rgb8", rgb.ravel()), "x"), rgb)
    np.testing.assert_array_equal(m.decode_image(_img("bgr8", rgb[..., ::-1].ravel()), "x"), rgb)
    bayer = m.decode_image(_img("bayer_rggb8", np.full(16, 7, np.uint8), 4, 4, 4), "x")
    assert bayer.shape == (4, 4, 3) and np.all(bayer == 7)
    with pytest.raises(RecordingError, match="needs 24 bytes"):
        m.decode_image(_img("rgb8", rgb.ravel()[:-1], step=12), "x")
    with pytest.raises(RecordingError, match="unsupported image encoding '32FC1'"):
        m.decode_image(_img("32FC1", np.zeros(24, np.uint8)), "x")
    bad = NS(format="jpeg", data=np.frombuffer(b"not a jpeg", np.uint8))
    with pytest.raises(RecordingError, match="cannot decode"):
        m.decode_compressed_image(bad, "x")
    with pytest.raises(RecordingError, match="depth"):
        m.decode_compressed_image(NS(format="16UC1; compressedDepth", data=b""), "x")


def test_sonar_image_orders():
    img = np.arange(12, dtype=np.uint8).reshape(4, 3)  # 4 ranges x 3 beams
    msg = NS(
        data_size=1,
        is_bigendian=False,
        azimuth_angles=np.array([-0.1, 0.0, 0.1]),
        ranges=np.array([1.0, 2.0, 3.0, 4.0]),
        intensities=img.ravel(),
        frequency=1.0,
    )
    np.testing.assert_array_equal(m.decode_sonar_image(msg, "x").image, img)
    msg.intensities = img.T.ravel()
    np.testing.assert_array_equal(m.decode_sonar_image(msg, "x", "beam_major").image, img)
    msg.azimuth_angles = np.array([0.1, 0.0, -0.1])  # decreasing: columns get flipped
    out = m.decode_sonar_image(msg, "x", "beam_major")
    np.testing.assert_array_equal(out.image, img[:, ::-1])
    msg.azimuth_angles = np.array([0.1, 0.2, -0.1])
    with pytest.raises(RecordingError, match="not strictly monotonic"):
        m.decode_sonar_image(msg, "x")


def _projected(n_r, n_b, dtype_code, nbytes, big):
    dirs = [NS(x=0.0, y=-np.sin(a), z=np.cos(a)) for a in np.linspace(-1, 1, n_b)]
    return NS(
        beam_directions=dirs,
        ranges=np.linspace(0.1, 2.0, n_r),
        ping_info=NS(frequency=1e6),
        image=NS(
            dtype=dtype_code,
            beam_count=n_b,
            is_bigendian=big,
            data=np.zeros(n_r * n_b * nbytes, np.uint8),
        ),
    )


def test_projected_sonar_image_axes_and_dtypes():
    msg = _projected(5, 4, 2, 2, True)
    vals = np.arange(20, dtype=">u2")
    msg.image.data = vals.view(np.uint8)
    scan = m.decode_projected_sonar_image(msg, "x")
    assert scan.image.dtype == np.float32
    np.testing.assert_array_equal(scan.image, vals.reshape(5, 4))
    np.testing.assert_allclose(scan.azimuths, np.linspace(-1, 1, 4), atol=1e-12)
    geo = m.scan_geometry(scan, 0.35, "test")
    np.testing.assert_allclose(geo.ranges(), np.linspace(0.1, 2.0, 5))
    msg.image.dtype = 42
    with pytest.raises(RecordingError, match="unknown sonar image dtype"):
        m.decode_projected_sonar_image(msg, "x")


@settings(max_examples=120, deadline=None)
@given(
    n_r=st.integers(0, 6),
    n_b=st.integers(0, 6),
    code=st.integers(0, 11),
    extra=st.integers(-3, 3),
    beams=st.integers(0, 7),
    big=st.booleans(),
)
def test_fuzz_projected_sonar_image(n_r, n_b, code, extra, beams, big):
    msg = _projected(n_r, n_b, code, 1, big)
    msg.image.data = np.zeros(max(n_r * n_b * 2 + extra, 0), np.uint8)
    msg.image.beam_count = beams
    try:
        scan = m.decode_projected_sonar_image(msg, "x")
    except RecordingError:
        return
    assert scan.image.shape == (len(scan.ranges), len(scan.azimuths))
    geo = m.scan_geometry(scan, 0.35, "fuzz")
    assert geo.image_shape() == scan.image.shape


@pytest.mark.parametrize("chunk", [618, 207, 512, 7, 5000])
def test_raw_data_reassembly_keeps_every_ping(chunk):
    """Oculus pings published as RawData chunks whose edges fall anywhere: none is lost."""
    from sonar_mast3r.io.oculus import encode_ping, parse_ping
    from sonar_mast3r.io.ros import msgdefs
    from sonar_mast3r.io.ros.reader import RosImportConfig, _Stream
    from sonar_mast3r.io.sync import TransformBuffer

    img = np.zeros((50, 8), np.uint8)
    pings = [encode_ping(img, np.linspace(-30, 30, 8), 0.01, ping_id=k) for k in range(4)]
    assert len(pings[0]) == 618
    status = b"\x53\x4f" + bytes(14)  # a 16-byte non-ping message (payload size 0)
    stream = b"junk" + pings[0] + status + b"".join(pings[1:])
    st = _Stream("sonar", "/raw", msgdefs.RAW_DATA, RosImportConfig(), TransformBuffer(), "x")
    fire = NS(data=np.frombuffer(status, np.uint8), direction=0)  # the other direction
    got = []
    for i in range(0, len(stream), chunk):
        assert st._reassemble(fire, i) == []
        part = NS(data=np.frombuffer(stream[i : i + chunk], np.uint8), direction=1)
        got += [(t, parse_ping(data).ping_id) for _, t, data in st._reassemble(part, i)]
    assert [p for _, p in got] == [0, 1, 2, 3]
    # each ping carries the time of the chunk it started in
    starts = [4, 4 + 618 + 16, 4 + 2 * 618 + 16, 4 + 3 * 618 + 16]
    assert [t for t, _ in got] == [s // chunk * chunk for s in starts]
    n_chunks = -(-len(stream) // chunk)
    assert st.rep.other == n_chunks + 2  # the fire messages, the junk, the status message
