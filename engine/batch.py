"""Depth for many inputs: images, folders, globs, videos and cameras, expanded into jobs and run
through a pipeline of threads (decode, infer, encode), with a progress bar and a summary.

Everything that handles one input is a plain function of picklable values, so that another
process can do the work of one input: ``expand`` (inputs -> Jobs, output names included) on a
driver, ``process(job, model, options)`` on a worker; ``run`` is the local, pipelined runner of
a whole list. Outputs are written atomically (``outputs``), so that an output that exists is
complete, which is what ``skip_existing`` relies on.
"""

from __future__ import annotations

import glob
import itertools
import os
import re
import statistics
import sys
import time
from collections.abc import Iterable, Iterator, Sequence
from dataclasses import dataclass, field
from typing import Any, Callable

import numpy as np

from .errors import InvalidInputError, MissingDependencyError, PyDNetError, shown
from .files import file_identity
from .media import (
    IMAGE_EXTENSIONS,
    VIDEO_EXTENSIONS,
    Camera,
    MediaError,
    Video,
    is_video,
    read_image,
    require,
)
from .outputs import (
    EXTENSIONS,
    FATAL_ERRNOS,
    RANGE_FRAMES,
    OutputError,
    VideoWriter,
    colorize,
    encode,
    make_folder,
    percentile_range,
    side_by_side,
    stale_temporaries,
    write_file,
)
from .stream import Pipeline


@dataclass(frozen=True)
class Options:
    """How to process every input: the network's level and input size, and how to write.

    value_range: the (min, max) disparity of the colour map's ends; None stretches each image
    on its own and each video by the range of its first frames. max_frames: the first frames
    of each video (or of a camera) only.
    """

    level: int = 1
    size: tuple[int, int] | None = None
    value_range: tuple[float, float] | None = None
    side_by_side: bool = False
    skip_existing: bool = False
    max_frames: int | None = None


@dataclass(frozen=True)
class Job:
    """One input and where its depth goes. ``output`` is a file, or for a video written frame
    by frame (any format but mp4) the folder of its frames, ``000000.EXT`` onwards."""

    source: str
    kind: str  # "image" or "video"
    output: str
    fmt: str
    make_folders: bool = True  # False when -o named the output file itself

    @property
    def per_frame(self) -> bool:
        return self.kind == "video" and self.fmt != "mp4"

    def frame_output(self, index: int) -> str:
        return os.path.join(self.output, f"{index:06d}{EXTENSIONS[self.fmt]}")


# ----------------------------------------------------------------------------- job expansion


def output_format(path: str) -> str | None:
    """The format an output file name asks for by its extension (png for .png), else None."""
    ext = os.path.splitext(path)[1].lower()
    return {".png": "png", ".npy": "npy", ".pfm": "pfm", ".mp4": "mp4"}.get(ext)


def named_format(output: str, named: str, fmt: str | None) -> str:
    """The format of an output file whose extension names one (``named``, see output_format):
    --format ``fmt`` if it agrees (png16 is a .png too) or is None, else InvalidInputError."""
    if fmt not in (None, named) and not (fmt == "png16" and named == "png"):
        raise InvalidInputError(f"-o {shown(output)} is a .{named} file but --format is {fmt}")
    return fmt or named


def expand(inputs: Sequence[str], output: str, fmt: str | None = None) -> list[Job]:
    """The jobs for INPUT... -o OUTPUT: each input is an image, a video, a folder (searched
    recursively for image and video extensions; hidden names skipped) or a glob (``**``
    matches folders recursively). Outputs mirror each input's tree under OUTPUT (a folder),
    with the format's extension; a single image or video with an OUTPUT that ends in a format's
    extension is written there. fmt: None for png (images) and mp4 (videos). An output that
    would replace one of the inputs is refused (InvalidInputError), before anything is written."""
    if not inputs:
        raise InvalidInputError("give at least one INPUT (an image, a video, a folder or a glob)")
    named = output_format(output)
    if len(inputs) == 1 and os.path.isfile(inputs[0]) and named and not os.path.isdir(output):
        source = inputs[0]
        kind = "video" if is_video(source) else "image"
        job_fmt = named_format(output, named, fmt)
        if kind == "video" and named != "mp4":
            raise InvalidInputError(
                f"{source!r} is a video: write it to an .mp4, or its frames to a folder "
                f"(-o FOLDER --format {job_fmt})"
            )
        jobs = [_job(source, kind, output, job_fmt, make_folders=False)]
        _refuse_overwriting_inputs(jobs)
        return jobs
    found: list[tuple[str, str]] = []  # (input file, its path relative to its root)
    for text in inputs:
        if os.path.isdir(text):
            inside = _walk(text, exclude=output)
            if not inside:
                raise MediaError(
                    f"no image or video in the folder {text!r} (searched recursively, by "
                    "extension; hidden names are skipped)"
                )
            found += inside
        elif os.path.isfile(text):
            found.append((text, os.path.basename(text)))
        elif glob.has_magic(text):
            matches = sorted(p for p in glob.glob(text, recursive=True) if os.path.isfile(p))
            if not matches:
                raise MediaError(f"no file matches {text!r}")
            root = _glob_root(text)
            found += [(p, os.path.relpath(p, root)) for p in matches]
        elif os.path.exists(text):
            raise MediaError(f"cannot read {text!r}: not a regular file or a folder")
        else:
            raise MediaError(f"cannot read {text!r}: no such file or folder")
    jobs: list[Job] = []
    sources: set[str] = set()
    writers: dict[str, str] = {}
    for source, relative in found:
        real = os.path.realpath(source)
        if real in sources:
            continue
        sources.add(real)
        kind = "video" if is_video(source) else "image"
        job_fmt = fmt or ("mp4" if kind == "video" else "png")
        stem = os.path.join(output, os.path.splitext(relative)[0])
        target = stem if kind == "video" and job_fmt != "mp4" else stem + EXTENSIONS[job_fmt]
        if target in writers:
            raise InvalidInputError(
                f"{writers[target]!r} and {source!r} would both write {target}; "
                "process them in separate runs or rename one"
            )
        writers[target] = source
        jobs.append(_job(source, kind, target, job_fmt, make_folders=True))
    _refuse_overwriting_inputs(jobs)
    return jobs


def _refuse_overwriting_inputs(jobs: Sequence[Job]) -> None:
    """InvalidInputError if an output of one job is the input of one (``photos/ -o photos/``
    names each .png input as its own output): the same file once links are resolved, or by
    another name (a hard link, a bind mount), as os.path.samefile tells. An output that does
    not exist replaces nothing; by a set of inputs, not by pairs, for big runs."""
    inputs: dict[tuple[int, int], str] = {}
    for job in jobs:
        identity = file_identity(job.source)
        if identity is not None:
            inputs.setdefault(identity, job.source)
    for job in jobs:
        targets = [job.output]
        if job.per_frame and os.path.isdir(job.output):
            targets = _frame_files(job)
        for target in targets:
            identity = file_identity(target)
            if identity is not None and identity in inputs:
                raise InvalidInputError(
                    f"the output {target} would replace the input {inputs[identity]} (the same "
                    "file); nothing was written: write to another folder or file name with -o"
                )


def _frame_files(job: Job) -> list[str]:
    """The files in a per-frame job's folder that its frames would replace (000000.EXT on)."""
    frame = re.compile(r"(\d{6,})" + re.escape(EXTENSIONS[job.fmt]))
    try:
        names = os.listdir(job.output)
    except OSError:
        return []  # writing there fails, and is reported, later
    return [
        job.frame_output(int(m[1]))
        for name in names
        if (m := frame.fullmatch(name)) and f"{int(m[1]):06d}" == m[1]
    ]


def _job(source: str, kind: str, output: str, fmt: str, *, make_folders: bool) -> Job:
    if fmt == "mp4" and kind != "video":
        raise InvalidInputError(f"{source!r} is an image: mp4 is for videos (use png)")
    return Job(source, kind, output, fmt, make_folders)


def _walk(root: str, exclude: str) -> list[tuple[str, str]]:
    """Images and videos under root, sorted, skipping hidden names and the output folder (so
    that writing into the input tree does not feed a later run its own outputs)."""
    wanted = IMAGE_EXTENSIONS | VIDEO_EXTENSIONS
    skip = os.path.realpath(exclude)
    found = []
    for folder, dirs, files in os.walk(root):
        dirs[:] = sorted(
            d
            for d in dirs
            if not d.startswith(".") and os.path.realpath(os.path.join(folder, d)) != skip
        )
        for name in sorted(files):
            path = os.path.join(folder, name)
            # only regular files (or links to them): a FIFO would block the run, a device never end
            if (
                not name.startswith(".")
                and os.path.splitext(name)[1].lower() in wanted
                and os.path.isfile(path)
            ):
                found.append((path, os.path.relpath(path, root)))
    return found


def _glob_root(pattern: str) -> str:
    """The folder of a glob before its first wildcard: what the output tree mirrors."""
    parts = pattern.replace(os.sep, "/").split("/")
    fixed = list(itertools.takewhile(lambda p: not glob.has_magic(p), parts[:-1]))
    if not fixed:
        return "."
    return "/".join(fixed) or "/"


def remove_stale_temporaries(jobs: Iterable[Job]) -> int:
    """Removes the temporary files that a killed run left beside these jobs' outputs; to call
    before any worker writes. Returns how many it removed."""
    patterns: dict[str, set[str]] = {}
    for job in jobs:
        if job.per_frame:
            patterns.setdefault(job.output, set()).add(r"\d+" + re.escape(EXTENSIONS[job.fmt]))
        else:
            folder = os.path.dirname(job.output) or "."
            patterns.setdefault(folder, set()).add(re.escape(os.path.basename(job.output)))
    removed = 0
    for folder, names in patterns.items():
        for path in stale_temporaries(folder, re.compile("|".join(sorted(names)))):
            try:
                os.unlink(path)
                removed += 1
            except OSError:
                pass  # another run's, or already gone: not ours to insist on
    return removed


# ----------------------------------------------------------------------------- one input


@dataclass
class _Event:
    """What the decoder says about a job: a frame to infer ("frame"), a frame whose output
    exists ("kept"), the job's end ("end"), its failure ("failed"), or a job skipped whole."""

    job: Job
    kind: str
    index: int = 0
    frame: np.ndarray | None = None
    fps: float = 0.0
    error: PyDNetError | None = None


def _range_from_first_frames(job: Job, options: Options) -> bool:
    """A video's colour range comes from its first frames (so they are always inferred)."""
    return job.kind == "video" and job.fmt in ("png", "mp4") and options.value_range is None


def decode(job: Job, options: Options) -> Iterator[_Event]:
    """The events of one job, decoding its frames; never raises for a bad input. An output
    that --skip-existing keeps is a regular file: a folder (or a FIFO) at its name is no output,
    and writing there fails as it does without the flag."""
    if options.skip_existing and not job.per_frame and os.path.isfile(job.output):
        yield _Event(job, "skipped")
        return
    try:
        if job.kind == "image":
            yield _Event(job, "frame", 0, read_image(job.source))
        else:
            with Video(job.source) as video:
                frames: Iterable[np.ndarray] = video
                if options.max_frames is not None:
                    frames = itertools.islice(frames, options.max_frames)
                needed = RANGE_FRAMES if _range_from_first_frames(job, options) else 0
                for index, frame in enumerate(frames):
                    if (
                        job.per_frame
                        and options.skip_existing
                        and index >= needed
                        and os.path.isfile(job.frame_output(index))
                    ):
                        yield _Event(job, "kept", index)
                    else:
                        yield _Event(job, "frame", index, frame, video.info.fps)
    except PyDNetError as e:
        yield _Event(job, "failed", error=e)
        return
    yield _Event(job, "end")


def _frame_count(job: Job, options: Options) -> int:
    """The number of frames the container announces (0 when unknown or unreadable)."""
    if job.kind == "image":
        return 1
    try:
        with Video(job.source) as video:
            count = video.info.frames
    except PyDNetError:
        return 0
    return count if options.max_frames is None else min(count, options.max_frames)


class _Sink:
    """Where the disparities of one job go: one file, an mp4, or one file per frame. A video's
    colour range (without --range) is that of its first RANGE_FRAMES frames, which are held
    until it is known."""

    def __init__(self, job: Job, options: Options, output_bound: float | None, fps: float) -> None:
        self.job, self.options, self.output_bound = job, options, output_bound
        self.written = 0
        self._range = options.value_range
        self._held: list[tuple[int, np.ndarray, np.ndarray]] = []
        self._video: VideoWriter | None = None
        if job.make_folders:
            make_folder(job.output if job.per_frame else os.path.dirname(job.output) or ".")
        if job.fmt == "mp4":
            self._video = VideoWriter(job.output, fps)

    def add(self, index: int, frame: np.ndarray, disparity: np.ndarray) -> None:
        if self._range is None and _range_from_first_frames(self.job, self.options):
            self._held.append((index, frame, disparity))
            if len(self._held) >= RANGE_FRAMES:
                self._release()
            return
        self._emit(index, frame, disparity)

    def _release(self) -> None:
        self._range = percentile_range(d for _, _, d in self._held)
        held, self._held = self._held, []
        for item in held:
            self._emit(*item)

    def _emit(self, index: int, frame: np.ndarray, disparity: np.ndarray) -> None:
        beside = frame if self.options.side_by_side else None
        if self._video is not None:
            colour = colorize(disparity, self._range)
            self._video.add(colour if beside is None else side_by_side(beside, colour))
            self.written += 1
            return
        path = self.job.frame_output(index) if self.job.per_frame else self.job.output
        if self.options.skip_existing and os.path.isfile(path):
            return  # inferred only for the colour range
        data = encode(
            disparity,
            self.job.fmt,
            output_bound=self.output_bound,
            value_range=self._range,
            image=beside,
        )
        write_file(path, data)
        self.written += 1

    def finish(self) -> None:
        if self._held:
            self._release()
        if self._video is not None:
            self._video.close()

    def abort(self) -> None:
        if self._video is not None:
            self._video.abort()


@dataclass
class Summary:
    """Counts of inputs written, skipped (their output existed) and failed, the frames
    inferred, and the inference time of each."""

    written: int = 0
    skipped: int = 0
    failed: int = 0
    frames: int = 0
    seconds: float = 0.0
    times: list[float] = field(default_factory=list)
    failures: list[tuple[str, str]] = field(default_factory=list)
    aborted: str | None = None  # the error that stopped the run (a full disk, for one)
    not_done: int = 0  # inputs not reached because the run stopped

    @property
    def exit_code(self) -> int:
        return 1 if self.failed or self.aborted else 0

    def text(self) -> str:
        line = f"{self.written} written, {self.skipped} skipped, {self.failed} failed"
        if self.not_done:
            line += f", {self.not_done} not done"
        if self.times:
            rate = self.frames / self.seconds if self.seconds > 0 else 0.0
            line += (
                f"; {self.frames} frame{'s' * (self.frames != 1)} in {self.seconds:.1f} s "
                f"({rate:.1f} frames/s), "
                f"median inference {statistics.median(self.times) * 1e3:.1f} ms per frame"
            )
        return line


class _Collector:
    """Takes each event with its inference result: writes through the job's sink, counts, and
    reports failures. Shared by the pipelined runner and by process()."""

    def __init__(
        self, output_bound: float | None, options: Options, report: Callable[[str], None]
    ) -> None:
        self.output_bound, self.options, self.report = output_bound, options, report
        self.summary = Summary()
        self._sinks: dict[Job, _Sink] = {}
        self._kept: set[Job] = set()
        self.dead: set[Job] = set()  # failed jobs: their remaining frames are not worked on

    def take(self, event: _Event, result: Any) -> int:
        """Handles one event; returns the frames it accounts for (for a progress bar).
        OutputError for the output location itself (a full disk) is raised: stop the run."""
        job = event.job
        if job in self.dead:
            return 1 if event.kind in ("frame", "kept") else 0
        try:
            if event.kind == "skipped":
                self.summary.skipped += 1
                return 0
            if event.kind == "failed":
                assert event.error is not None
                self._fail(job, event.error)
                return 0
            if event.kind == "kept":
                self._kept.add(job)
                return 1
            if event.kind == "frame":
                if isinstance(result, PyDNetError):
                    self._fail(job, result)
                    return 1
                disparity, seconds = result
                self.summary.frames += 1
                self.summary.times.append(seconds)
                sink = self._sinks.get(job)
                if sink is None:
                    sink = self._sinks[job] = _Sink(job, self.options, self.output_bound, event.fps)
                sink.add(event.index, event.frame, disparity)
                return 1
            sink = self._sinks.pop(job, None)  # "end"
            if sink is not None:
                sink.finish()
            if sink is not None and sink.written:
                self.summary.written += 1
            elif job in self._kept:
                self.summary.skipped += 1
            else:
                self._fail(job, MediaError(f"{job.source!r} has no frames"))
        except OutputError as e:
            fatal = getattr(e, "errno", None) in FATAL_ERRNOS
            self._fail(job, e, quiet=fatal)  # a fatal error is reported once, by the caller
            if fatal:
                self.abort()
                raise
        return 0

    def _fail(self, job: Job, error: PyDNetError, quiet: bool = False) -> None:
        sink = self._sinks.pop(job, None)
        if sink is not None:
            sink.abort()
        self.dead.add(job)
        self.summary.failed += 1
        self.summary.failures.append((job.source, str(error)))
        if not quiet:
            self.report(f"failed: {error}")

    def abort(self) -> None:
        """Removes whatever is half-made (unfinished videos)."""
        for sink in self._sinks.values():
            sink.abort()
        self._sinks.clear()


def _inference(model: Any, options: Options, dead: set[Job]) -> Callable[[_Event], Any]:
    """The network stage: (disparity, seconds) for a frame event, the error for a frame the
    model refuses, None for other events and for the frames of failed jobs."""
    size = model.network_size(options.size)

    def infer(event: _Event) -> Any:
        if event.kind != "frame" or event.job in dead:
            return None
        start = time.perf_counter()
        try:
            disparity = model.infer(event.frame, options.level, size=size)
        except PyDNetError as e:
            return e
        return disparity, time.perf_counter() - start

    return infer


def _stderr(message: str) -> None:
    print(message, file=sys.stderr)


def process(
    job: Job, model: Any, options: Options, report: Callable[[str], None] = _stderr
) -> Summary:
    """One input, start to finish, in the calling thread: decode, infer and write each frame.
    For a worker that handles inputs one at a time; ``run`` overlaps the stages instead."""
    collector = _Collector(model.info.output_bound, options, report)
    infer = _inference(model, options, collector.dead)
    start = time.perf_counter()
    try:
        for event in _live_events([job], options, collector.dead):
            collector.take(event, infer(event))
    except OutputError as e:
        collector.summary.aborted = str(e)
    except BaseException:
        collector.abort()
        raise
    collector.summary.seconds = time.perf_counter() - start
    return collector.summary


def run(
    jobs: Sequence[Job],
    model: Any,
    options: Options,
    *,
    progress: bool | None = None,
    report: Callable[[str], None] = _stderr,
    remove_stale: bool = True,
) -> Summary:
    """Every job, pipelined: one thread decodes, one runs the network, and the calling thread
    writes. progress: a tqdm bar on stderr (None: when stderr is a terminal). A failed input is
    reported and counted; an output location that cannot be written to (full, read-only) stops
    the run, with the error in ``Summary.aborted``. Interrupting (Ctrl-C) leaves no partial
    file. remove_stale: False when the caller removes what killed runs left (a cluster's
    driver does, once for all its workers, instead of every worker listing the folders)."""
    if remove_stale:
        remove_stale_temporaries(jobs)
    bar = progress_bar((frames_to_do(job, options) for job in jobs), progress)
    if bar is not None:
        report = bar.write
    collector = _Collector(model.info.output_bound, options, report)
    start = time.perf_counter()
    try:
        events = _live_events(jobs, options, collector.dead)
        with Pipeline(events, _inference(model, options, collector.dead)) as pipeline:
            for event, result in pipeline:
                done = collector.take(event, result)
                if bar is not None and done:
                    bar.update(done)
    except OutputError as e:
        collector.summary.aborted = str(e)
    except BaseException:
        collector.abort()
        raise
    finally:
        if bar is not None:
            bar.close()
    summary = collector.summary
    summary.seconds = time.perf_counter() - start
    if summary.aborted:
        summary.not_done = len(jobs) - summary.written - summary.skipped - summary.failed
    return summary


def check_model(model: Any, options: Options) -> None:
    """InvalidInputError unless the model runs at the options' size and level."""
    model.network_size(options.size)
    if not 1 <= options.level <= model.info.output_levels:
        raise InvalidInputError(
            f"--level {options.level}: this model has levels 1..{model.info.output_levels} with "
            "an output"
        )


def _live_events(jobs: Sequence[Job], options: Options, dead: set[Job]) -> Iterator[_Event]:
    """The events of every job in turn; a job that has failed (a write, a frame the model
    refused) is not decoded further."""
    for job in jobs:
        for event in decode(job, options):
            if job in dead:
                break
            yield event


def frames_to_do(job: Job, options: Options) -> int:
    """The frames of a job to count in a progress bar's total, for its ETA: a video's as its
    container announces them; none for an output that --skip-existing will keep."""
    if options.skip_existing and not job.per_frame and os.path.isfile(job.output):
        return 0
    return _frame_count(job, options)


def progress_bar(frames: Iterable[int], progress: bool | None) -> Any:
    """A tqdm bar on stderr for the sum of ``frames`` (taken only when there is a bar), or None:
    progress False, or None and stderr is not a terminal, or tqdm is missing."""
    if progress is False or (progress is None and not sys.stderr.isatty()):
        return None
    try:
        tqdm = require("tqdm", "the progress bar").tqdm
    except PyDNetError as e:
        if progress:
            _stderr(f"note: no progress bar: {e}")
        return None
    total = sum(frames)
    return tqdm(total=total or None, unit="frame", dynamic_ncols=True, file=sys.stderr)


# ----------------------------------------------------------------------------- camera


@dataclass
class CameraSummary:
    read: int = 0
    processed: int = 0
    dropped: int = 0
    seconds: float = 0.0
    latencies: list[float] = field(default_factory=list)

    def text(self) -> str:
        line = (
            f"camera: {self.read} frames read, {self.processed} processed, {self.dropped} dropped"
        )
        if self.latencies:
            line += (
                f"; {self.processed / self.seconds:.1f} frames/s, median latency "
                f"{statistics.median(self.latencies) * 1e3:.1f} ms"
            )
        return line


WINDOW = "pydnet: input | depth (q or Esc to quit)"


def open_window() -> Any:
    """OpenCV with the display window open, or an error that says which build is needed."""
    cv2 = require("cv2", "the camera window")
    try:
        cv2.namedWindow(WINDOW, cv2.WINDOW_NORMAL)
    except cv2.error:
        raise MissingDependencyError(
            "the camera window needs OpenCV's GUI build: pip uninstall opencv-python-headless "
            "&& pip install opencv-python (or pass --no-window -o OUT to write the frames)"
        ) from None
    return cv2


def run_camera(
    model: Any,
    source: int | str,
    options: Options,
    *,
    output: str | None = None,
    fmt: str | None = None,
    window: bool = True,
) -> CameraSummary:
    """Live depth from a camera (a device index, a URL, or a video file played in real time):
    always the newest frame (Model.stream's latest_only). Shows the input and the depth in a
    window (q or Esc ends), and/or writes each processed frame to ``output`` (an .mp4, or a
    folder of frames named by their capture index). Ends at the source's end, after
    options.max_frames frames read, or on Ctrl-C."""
    cv2 = open_window() if window else None
    job = None
    if output is not None:
        job_fmt = fmt or output_format(output) or "png"
        job = Job(str(source), "video", output, job_fmt, make_folders=job_fmt != "mp4")
    summary = CameraSummary()
    size = model.network_size(options.size)
    with Camera(source) as camera:
        sink = None if job is None else _Sink(job, options, model.info.output_bound, camera.fps)
        frames: Iterable[tuple[int, np.ndarray]] = enumerate(camera)
        if options.max_frames is not None:
            frames = itertools.islice(frames, options.max_frames)
        # (index, frame, arrival time): the time is taken in the reader thread, as it arrives
        arrivals = ((i, frame, time.perf_counter()) for i, frame in frames)
        pipeline = Pipeline(
            arrivals,
            lambda item: model.infer(item[1], options.level, size=size),
            latest_only=True,
        )
        start = time.perf_counter()
        # the window's colour range, like a video's: that of the first frames, unless fixed
        shown_range, first = options.value_range, []
        try:
            for (index, frame, arrived), disparity in pipeline:
                summary.latencies.append(time.perf_counter() - arrived)
                summary.processed += 1
                if sink is not None:
                    sink.add(index, frame, disparity)
                if cv2 is not None:
                    if options.value_range is None and len(first) < RANGE_FRAMES:
                        first.append(disparity)
                        shown_range = percentile_range(first)
                    shown = side_by_side(frame, colorize(disparity, shown_range))
                    cv2.imshow(WINDOW, cv2.cvtColor(shown, cv2.COLOR_RGB2BGR))
                    if cv2.waitKey(1) & 0xFF in (ord("q"), 27):
                        break
            if sink is not None:
                sink.finish()
        except BaseException:
            if sink is not None:
                sink.abort()
            raise
        finally:
            pipeline.close()
            summary.read, summary.dropped = camera.index, pipeline.dropped
            summary.seconds = time.perf_counter() - start
            if cv2 is not None:
                cv2.destroyAllWindows()
    return summary
