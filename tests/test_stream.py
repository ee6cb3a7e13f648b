"""Model.stream: every frame once and in order, or (latest_only) the newest frame each time."""

from __future__ import annotations

import statistics
import threading
import time

import numpy as np
import pytest

import pydnet_engine
from conftest import model_bytes, random_input
from pydnet_engine import InvalidInputError

SIZE = (128, 256)  # frames at a network size: the network reads them in place


@pytest.fixture(scope="module")
def model():
    return pydnet_engine.load_bytes(model_bytes(), threads=2)


def frames(count: int, seed: int = 0) -> list[np.ndarray]:
    return [(random_input(*SIZE, seed=seed + i) * 255).astype(np.uint8) for i in range(count)]


def test_every_frame_once_in_order(model):
    source = frames(12)
    got = list(model.stream(iter(source), level=2, size=SIZE))
    assert [f is s for (f, _), s in zip(got, source)] == [True] * len(source)
    for (_, disparity), original in zip(got, source):
        np.testing.assert_array_equal(disparity, model.infer(original, 2, size=SIZE))


def test_bgr_frames(model):
    source = frames(3)
    got = list(model.stream([np.ascontiguousarray(f[:, :, ::-1]) for f in source], 3,
                            size=SIZE, channels="bgr"))  # fmt: skip
    for (_, disparity), original in zip(got, source):
        np.testing.assert_array_equal(disparity, model.infer(original, 3, size=SIZE))


class PacedSource:
    """A live source: frame k becomes available at start + k * period, whether or not anyone
    is reading (a reader that falls behind gets the frames that are there, late). Each frame is
    its own array object (a view of one of a few images), so a result tells which frame it was;
    arrival[k] is when frame k became available: its time in the schedule, as for a camera,
    even if the reader took it later."""

    def __init__(self, images: list[np.ndarray], count: int, period: float) -> None:
        self.views = [images[k % len(images)][:] for k in range(count)]
        self.index = {id(v): k for k, v in enumerate(self.views)}
        self.period = period
        self.arrival: dict[int, float] = {}
        self.closed = threading.Event()

    def __iter__(self):
        start = time.perf_counter()
        try:
            for k, view in enumerate(self.views):
                wait = start + k * self.period - time.perf_counter()
                if wait > 0:
                    time.sleep(wait)
                self.arrival[k] = start + k * self.period
                yield view
        finally:
            self.closed.set()


@pytest.fixture(scope="module")
def paced():
    """One network thread (on a busy machine two threads meeting at barriers vary tenfold from
    call to call; one does not) and a frame period of a quarter of the fastest of 5 timed
    inferences, so that the source is faster than the network whatever the load does."""
    model = pydnet_engine.load_bytes(model_bytes(), threads=1)
    images = frames(8)
    model.infer(images[0], 1, size=SIZE)  # warm up
    timings = []
    for image in images[:5]:
        t0 = time.perf_counter()
        model.infer(image, 1, size=SIZE)
        timings.append(time.perf_counter() - t0)
    return model, images, min(timings) / 4


def latency_ratio(model, source: PacedSource, **options):
    """Runs the stream; returns the mean latency from arrival to result in units of the mean
    time between two results (the inference time of the same run, as the network never
    idles), the frames processed, their results, and the stream."""
    stream = model.stream(source, level=1, size=SIZE, **options)
    indices, done, results = [], [], {}
    for frame, disparity in stream:
        done.append(time.perf_counter())
        indices.append(source.index[id(frame)])
        results[indices[-1]] = disparity
    latency = statistics.mean(t - source.arrival[k] for k, t in zip(indices, done))
    between = statistics.mean(np.diff(done))
    print(f"{len(indices)} processed, {stream.dropped} dropped; mean latency "
          f"{latency * 1e3:.1f} ms, {between * 1e3:.1f} ms between results")  # fmt: skip
    return latency / between, indices, results, stream


def test_latest_only_keeps_latency_at_one_inference(paced):
    """200 frames arriving 4 times faster than the network. The properties: no frame twice,
    in order, the newest taken (the last frame is always processed), frames dropped; and the
    latency from a frame's arrival to its result stays under 2 inference times on average
    (about 1.1 here; the control below shows a queue's)."""
    model, images, period = paced
    source = PacedSource(images, 200, period)
    ratio, indices, results, stream = latency_ratio(model, source, latest_only=True)
    assert indices == sorted(set(indices)), "a frame was processed twice or out of order"
    assert indices[-1] == 199, "the newest frame, the last, must be processed"
    assert stream.dropped == 200 - len(indices) > 0
    for k in indices[::4]:
        np.testing.assert_array_equal(results[k], model.infer(source.views[k], 1, size=SIZE))
    assert ratio < 2


def test_without_latest_only_nothing_is_dropped(paced):
    """The control: the same kind of source without latest_only loses nothing and keeps the
    order, and its latency grows with the queue (about 20 inference times over 60 frames),
    which the bound above would catch."""
    model, images, period = paced
    source = PacedSource(images, 60, period)
    ratio, indices, _, stream = latency_ratio(model, source)
    assert indices == list(range(60)) and stream.dropped == 0
    assert ratio > 2


def test_source_error_comes_after_the_frames_before_it(model):
    def source():
        yield from frames(3)
        raise OSError("camera unplugged")

    got = []
    with pytest.raises(OSError, match="camera unplugged"):
        for _, disparity in model.stream(source(), 4, size=SIZE):
            got.append(disparity)
    assert len(got) == 3


def test_bad_frame_stops_the_stream_with_its_error(model):
    source = [*frames(2), np.zeros((8, 8), np.uint8), *frames(2)]
    got = []
    with pytest.raises(InvalidInputError, match="shape"):
        for _, disparity in model.stream(source, 4, size=SIZE):
            got.append(disparity)
    assert len(got) == 2


def test_leaving_early_stops_the_threads_and_closes_the_source(model):
    source = PacedSource(frames(4), 50, 0.0)
    before = threading.active_count()
    for count, _ in enumerate(model.stream(source, 4, size=SIZE)):
        if count == 2:
            break
    assert source.closed.wait(10), "the source was not closed"
    deadline = time.monotonic() + 10
    while threading.active_count() > before and time.monotonic() < deadline:
        time.sleep(0.01)
    assert threading.active_count() == before


def test_level_and_size_are_checked_before_reading(model):
    read = []

    def source():
        read.append(1)
        yield frames(1)[0]

    with pytest.raises(InvalidInputError, match="level"):
        model.stream(source(), 9)
    with pytest.raises(InvalidInputError, match="size"):
        model.stream(source(), 1, size=(100, 100))
    assert read == []


@pytest.mark.parametrize("source", [5, None, 2.5])
def test_a_source_that_is_not_iterable_is_refused_before_any_thread(model, source):
    """It used to be a TypeError from iter(); now the family's error, naming what is taken."""
    before = threading.active_count()
    with pytest.raises(InvalidInputError, match="iterable of frames") as caught:
        model.stream(source, 1, size=SIZE)
    assert type(source).__name__ in str(caught.value)
    assert threading.active_count() == before


def test_pipeline_arguments_are_checked():
    from pydnet_engine.stream import Pipeline

    with pytest.raises(InvalidInputError, match="fn must be callable"):
        Pipeline([1, 2], "not a function")
    # a queue of 0 would never take an item, and the first next() would wait for ever
    for depth in (0, -1, 1.5, True):
        with pytest.raises(InvalidInputError, match="depth must be a positive integer"):
            Pipeline([1, 2], lambda x: x, depth=depth)
    assert list(Pipeline([1, 2], lambda x: 2 * x, depth=np.int64(1))) == [(1, 2), (2, 4)]
