"""The whistle detector and agent: audio -> FFT frames -> short / long whistles -> ``whistle``.

The paper's detector: 44.1 kHz mono audio in frames of 8192 samples (0.186 s), each
Hamming-windowed and Fourier-transformed; a frame "whistles" when its spectrum has a narrow peak (at
most 5 bins above half the peak's magnitude) above about 1 kHz. A run of 1-4 whistling frames is a
short whistle, reported when the run ends; a run of 5 or more (about 0.9 s) is a long whistle,
reported as its 5th frame arrives.

Added to the paper's rules, none of which depends on the recording gain (scaling the whole signal
changes no decision):

- a loudness gate: the peak must stand ``min_ratio_db`` above the median magnitude of the band, i.e.
  above the noise floor of the same frame;
- a harmonic-sound test: a voiced sound (speech, song) whose strongest harmonic is at f has another
  harmonic between f/2 and f - f0; a component there within ``max_lower_db`` of the peak that also
  stands out of the noise floor means the frame is not a whistle;
- bridging: a run of whistling frames survives up to ``bridge_frames`` frames that fail (a pitch break
  or a noise burst), so that a long whistle in noise is not split into a short and a long one.

Broadband noise never has a narrow peak (hundreds of bins come within half of its largest one); voiced
speech has many harmonics of similar strength, smeared by vibrato.

Audio comes from a WAV file (``WavSource``, any PCM or float format, resampled to 44.1 kHz), a
simulated stream (``SimulatedAudio``: noise plus whistles on demand, for the simulated examiner), or a
microphone through the optional package ``sounddevice`` (``MicrophoneSource``).

One concept: the whistle channel, from audio samples to whistle events on the blackboard. It stays one
file because the sources deliver what the detector reads (44.1 kHz mono float samples, WAV files
resampled to it) and the simulated whistles are timed against its short / long rule.
"""

from __future__ import annotations

import dataclasses
import enum
import os
import struct
import threading
import time
import wave
from pathlib import Path
from typing import Sequence

import numpy as np

from oneshot.agents.base import Agent, StopAgent, Wake
from oneshot.errors import InputError
from oneshot.io import atomic_path

SAMPLE_RATE = 44100
FRAME = 8192


class Whistle(enum.IntEnum):
    """The kinds of whistle, with the paper's codes: 1 short (store a pair), 2 long (toggle the mode)."""

    SHORT = 1
    LONG = 2


@dataclasses.dataclass(frozen=True)
class WhistleConfig:
    """Settings of the detector (static).

    Attributes:
      sample_rate: Hz; audio of other rates is resampled to this before detection.
      frame: samples a frame (non-overlapping).
      min_hz, max_hz: where the whistle's peak is searched [Hz].
      band_hz: the band in which bins above half the peak are counted and the median is taken [Hz].
      max_bins: at most this many bins of the band may exceed half the peak's magnitude.
      min_ratio_db: the peak must exceed the band's median magnitude by this much [dB, 20 log10].
      max_lower_db: a component between f/2 and f - ``lower_guard_hz`` at least this loud relative to
        the peak (and above the noise gate) marks a harmonic sound [dB].
      lower_guard_hz: how far below the peak that search stops [Hz] (below the lowest voice f0).
      long_frames: a run of at least this many whistling frames is a long whistle.
      bridge_frames: failing frames a run may contain between whistling ones.
    """

    sample_rate: int = SAMPLE_RATE
    frame: int = FRAME
    min_hz: float = 1000.0
    max_hz: float = 5000.0
    band_hz: tuple[float, float] = (100.0, 10000.0)
    max_bins: int = 5
    min_ratio_db: float = 20.0
    max_lower_db: float = -20.0
    lower_guard_hz: float = 60.0
    long_frames: int = 5
    bridge_frames: int = 1

    def __post_init__(self):
        nyquist = self.sample_rate / 2
        if not 0 < self.min_hz < self.max_hz <= nyquist:
            raise InputError(f"whistle: need 0 < min_hz < max_hz <= {nyquist:g} Hz, got {self.min_hz}, {self.max_hz}")
        lo, hi = self.band_hz
        if not (0 <= lo <= self.min_hz and self.max_hz <= hi <= nyquist):
            raise InputError(f"whistle: band_hz {self.band_hz} must contain [{self.min_hz}, {self.max_hz}] within Nyquist")
        if self.frame < 256 or self.max_bins < 1 or self.long_frames < 2 or self.bridge_frames < 0:
            raise InputError("whistle: need frame >= 256, max_bins >= 1, long_frames >= 2, bridge_frames >= 0")

    @property
    def frame_s(self) -> float:
        return self.frame / self.sample_rate

    def bins(self, lo_hz: float, hi_hz: float) -> slice:
        df = self.sample_rate / self.frame
        return slice(int(np.ceil(lo_hz / df)), int(np.floor(hi_hz / df)) + 1)


@dataclasses.dataclass(frozen=True)
class FrameMeasures:
    """What the detector measures in each frame; every field has shape (T,) for T frames.

    Attributes:
      peak_hz: frequency of the strongest bin in [min_hz, max_hz], refined by a parabola [Hz].
      n_above: bins of the band above half that peak's magnitude (the peak included).
      ratio_db: 20 log10(peak / median magnitude of the band) [dB]; gain-independent.
      lower_db: 20 log10(strongest bin between f/2 and f - guard / peak) [dB] (-inf if none).
      harmonic: a component there marks a harmonic sound (see ``WhistleConfig.max_lower_db``).
      whistling: the frame passes every test.
    """

    peak_hz: np.ndarray
    n_above: np.ndarray
    ratio_db: np.ndarray
    lower_db: np.ndarray
    harmonic: np.ndarray
    whistling: np.ndarray


@dataclasses.dataclass(frozen=True)
class WhistleEvent:
    """A detected whistle.

    Attributes:
      kind: ``Whistle.SHORT`` or ``Whistle.LONG``.
      start_s: stream time of its first whistling frame [s] (from the start of the audio).
      duration_s: whistling frames x frame length [s] (for a long one, up to when it was reported).
      frequency_hz: median peak frequency over its frames [Hz].
      frames: number of whistling frames.
    """

    kind: Whistle
    start_s: float
    duration_s: float
    frequency_hz: float
    frames: int


def frame_measures(frames: np.ndarray, config: WhistleConfig = WhistleConfig()) -> FrameMeasures:
    """Measure T frames at once.

    Args:
      frames: (T, N) audio samples, N = ``config.frame``, any scale.
      config: the detector's settings.

    Returns:
      ``FrameMeasures`` with (T,) fields.
    """
    frames = np.asarray(frames, dtype=np.float64)
    if frames.ndim != 2 or frames.shape[1] != config.frame:
        raise InputError(f"whistle: frames must be (T, {config.frame}), got {frames.shape}")
    mag = np.abs(np.fft.rfft(frames * np.hamming(config.frame), axis=-1))
    band = mag[:, config.bins(*config.band_hz)]
    search = config.bins(config.min_hz, config.max_hz)
    k = np.argmax(mag[:, search], axis=-1) + search.start
    rows = np.arange(len(mag))
    peak = mag[rows, k]
    n_above = np.sum(band > 0.5 * peak[:, None], axis=-1)
    median = np.median(band, axis=-1)
    tiny = np.finfo(np.float64).tiny
    ratio_db = 20 * np.log10(np.maximum(peak, tiny) / np.maximum(median, tiny))
    ln = np.log(np.maximum(mag[rows[:, None], k[:, None] + np.array([-1, 0, 1])], tiny))
    denom = ln[:, 0] - 2 * ln[:, 1] + ln[:, 2]
    offset = np.where(denom < 0, 0.5 * (ln[:, 0] - ln[:, 2]) / np.where(denom < 0, denom, -1.0), 0.0)
    df = config.sample_rate / config.frame
    peak_hz = (k + np.clip(offset, -0.5, 0.5)) * df
    idx = np.arange(mag.shape[1])
    lower_region = (idx[None] >= np.maximum(k / 2, config.band_hz[0] / df)[:, None]) & (
        idx[None] <= (k - config.lower_guard_hz / df)[:, None])
    lower = np.max(np.where(lower_region, mag, 0.0), axis=-1)
    lower_db = 20 * np.log10(np.maximum(lower, tiny) / np.maximum(peak, tiny))
    gate = 10 ** (config.min_ratio_db / 20)
    harmonic = (lower_db >= config.max_lower_db) & (lower >= gate * median)
    whistling = (peak > tiny) & (n_above <= config.max_bins) & (peak >= gate * median) & ~harmonic
    return FrameMeasures(peak_hz, n_above, ratio_db, lower_db, harmonic, whistling)


def frames_of(samples: np.ndarray, frame: int = FRAME) -> np.ndarray:
    """(T, frame) view of the whole frames of a 1-d signal (a tail shorter than a frame is left out)."""
    samples = np.asarray(samples)
    t = len(samples) // frame
    return samples[: t * frame].reshape(t, frame)


class WhistleDetector:
    """Streaming detector: push audio in chunks of any size, get whistle events as they complete.

    Args:
      config: the detector's settings.
    """

    def __init__(self, config: WhistleConfig = WhistleConfig()):
        self.config = config
        self.frames_seen = 0
        self._buffer = np.zeros(0, np.float64)
        self._run: list[float] = []
        self._run_start = 0
        self._gap = 0
        self._long_sent = False

    def push(self, samples: np.ndarray) -> list[WhistleEvent]:
        """Add mono samples at ``config.sample_rate``; returns the whistles completed by them, in order."""
        samples = np.asarray(samples, dtype=np.float64).reshape(-1)
        self._buffer = np.concatenate([self._buffer, samples])
        n = len(self._buffer) // self.config.frame
        if n == 0:
            return []
        frames = frames_of(self._buffer, self.config.frame)
        self._buffer = self._buffer[n * self.config.frame:]
        m = frame_measures(frames, self.config)
        events = []
        for whistling, hz in zip(m.whistling, m.peak_hz):
            events.extend(self._advance(bool(whistling), float(hz)))
        return events

    def flush(self) -> list[WhistleEvent]:
        """End of the stream: report a short whistle still open (the partial frame is dropped)."""
        self._buffer = np.zeros(0, np.float64)
        events = self._end_run()
        self._gap = 0
        return events

    def _advance(self, whistling: bool, hz: float) -> list[WhistleEvent]:
        index = self.frames_seen
        self.frames_seen += 1
        if whistling:
            if not self._run:
                self._run_start = index
            self._gap = 0
            self._run.append(hz)
            if len(self._run) == self.config.long_frames:
                self._long_sent = True
                return [self._event(Whistle.LONG)]
            return []
        if not self._run:
            return []
        self._gap += 1
        if self._gap <= self.config.bridge_frames:
            return []
        return self._end_run()

    def _end_run(self) -> list[WhistleEvent]:
        events = [self._event(Whistle.SHORT)] if self._run and not self._long_sent else []
        self._run, self._long_sent, self._gap = [], False, 0
        return events

    def _event(self, kind: Whistle) -> WhistleEvent:
        cfg = self.config
        n = len(self._run)
        return WhistleEvent(kind, self._run_start * cfg.frame_s, n * cfg.frame_s, float(np.median(self._run)), n)


def detect(samples: np.ndarray, config: WhistleConfig = WhistleConfig()) -> list[WhistleEvent]:
    """All whistles in a whole recording (mono, at ``config.sample_rate``), as the stream would give them."""
    det = WhistleDetector(config)
    return det.push(samples) + det.flush()


# -- audio files ---------------------------------------------------------------------------------

_PCM, _FLOAT, _EXTENSIBLE = 1, 3, 0xFFFE


def read_wav(path: str | os.PathLike) -> tuple[np.ndarray, int]:
    """Read a WAV file: PCM 8/16/24/32-bit or float 32/64, any channel count.

    Returns:
      (samples (S,) float32 mono in [-1, 1] (the mean of the channels), sample rate [Hz]).

    Raises:
      InputError: the file is missing or not a WAV file this reader understands (naming the file).
    """
    path = Path(path)
    try:
        data = path.read_bytes()
    except OSError as e:
        raise InputError(f"{path}: cannot read audio file ({e.strerror})") from None
    if len(data) < 12 or data[:4] != b"RIFF" or data[8:12] != b"WAVE":
        raise InputError(f"{path}: not a WAV file (no RIFF/WAVE header)")
    fmt = payload = None
    pos = 12
    while pos + 8 <= len(data):
        cid, size = data[pos:pos + 4], struct.unpack("<I", data[pos + 4:pos + 8])[0]
        body = data[pos + 8:pos + 8 + size]
        if cid == b"fmt ":
            fmt = body
        elif cid == b"data":
            payload = body
        pos += 8 + size + (size & 1)
    if fmt is None or len(fmt) < 16 or payload is None:
        raise InputError(f"{path}: WAV file without a fmt or data chunk")
    tag, channels, rate, _, block, bits = struct.unpack("<HHIIHH", fmt[:16])
    if tag == _EXTENSIBLE and len(fmt) >= 26:
        tag = struct.unpack("<H", fmt[24:26])[0]
    if channels < 1 or rate < 1 or block < 1:
        raise InputError(f"{path}: WAV header has {channels} channels at {rate} Hz")
    width = block // channels
    n = len(payload) // block
    raw = payload[: n * block]
    if tag == _PCM and width == 1:
        x = (np.frombuffer(raw, np.uint8).astype(np.float32) - 128.0) / 128.0
    elif tag == _PCM and width == 2:
        x = np.frombuffer(raw, "<i2").astype(np.float32) / 32768.0
    elif tag == _PCM and width == 3:
        b = np.frombuffer(raw, np.uint8).reshape(-1, 3).astype(np.int32)
        v = b[:, 0] | (b[:, 1] << 8) | (b[:, 2] << 16)
        x = (np.where(v >= 1 << 23, v - (1 << 24), v)).astype(np.float32) / float(1 << 23)
    elif tag == _PCM and width == 4:
        x = np.frombuffer(raw, "<i4").astype(np.float32) / float(1 << 31)
    elif tag == _FLOAT and width in (4, 8):
        x = np.frombuffer(raw, "<f4" if width == 4 else "<f8").astype(np.float32)
    else:
        raise InputError(f"{path}: unsupported WAV encoding (format {tag}, {bits} bits); use PCM or float")
    return x.reshape(n, channels).mean(axis=1), int(rate)


def write_wav(path: str | os.PathLike, samples: np.ndarray, sample_rate: int = SAMPLE_RATE) -> Path:
    """Write mono samples in [-1, 1] as a 16-bit PCM WAV file (atomically); values beyond are clipped."""
    pcm = np.clip(np.round(np.asarray(samples, np.float64) * 32768), -32768, 32767).astype("<i2")
    with atomic_path(path, suffix=".wav") as tmp:
        with wave.open(str(tmp), "wb") as w:
            w.setnchannels(1)
            w.setsampwidth(2)
            w.setframerate(int(sample_rate))
            w.writeframes(pcm.tobytes())
    return Path(path)


def resample(samples: np.ndarray, rate: int, to: int = SAMPLE_RATE) -> np.ndarray:
    """Linear-interpolation resampling of a mono signal from ``rate`` to ``to`` Hz (enough for whistles)."""
    if rate == to:
        return np.asarray(samples, np.float32)
    n = int(round(len(samples) * to / rate))
    t = np.arange(n) * (rate / to)
    return np.interp(t, np.arange(len(samples)), samples).astype(np.float32)


# -- synthetic sounds ----------------------------------------------------------------------------

def whistle_tone(duration_s: float, frequency_hz: float = 2000.0, amplitude: float = 0.3,
                 drift: float = 0.01, sample_rate: int = SAMPLE_RATE, rng: np.random.Generator | None = None) -> np.ndarray:
    """A synthetic whistle: a tone whose pitch wanders by ``drift`` (relative) at 0.2-0.6 Hz, 10 ms fades.

    Returns:
      (round(duration_s * sample_rate),) float32.
    """
    rng = np.random.default_rng() if rng is None else rng
    n = int(round(duration_s * sample_rate))
    t = np.arange(n) / sample_rate
    phase0, rate = rng.uniform(0, 2 * np.pi), rng.uniform(0.2, 0.6)
    f = frequency_hz * (1 + drift * np.sin(2 * np.pi * rate * t + phase0))
    phase = 2 * np.pi * np.cumsum(f) / sample_rate
    env = np.clip(np.minimum(t, n / sample_rate - t) / 0.01, 0.0, 1.0)
    return (amplitude * env * np.sin(phase)).astype(np.float32)


def noise(n: int, level: float = 0.01, colour: str = "white", rng: np.random.Generator | None = None) -> np.ndarray:
    """White or pink (1/f power) Gaussian noise of RMS ``level``: (n,) float32."""
    rng = np.random.default_rng() if rng is None else rng
    x = rng.standard_normal(n)
    if colour == "pink":
        spec = np.fft.rfft(x)
        f = np.arange(len(spec), dtype=np.float64)
        f[0] = 1.0
        x = np.fft.irfft(spec / np.sqrt(f), n)
    elif colour != "white":
        raise InputError(f"noise colour must be 'white' or 'pink', got {colour!r}")
    x = x / max(float(np.sqrt(np.mean(x ** 2))), 1e-12)
    return (level * x).astype(np.float32)


# -- audio sources -------------------------------------------------------------------------------

class AudioSource:
    """Gives mono float audio at ``sample_rate`` (Hz): ``read(n)`` returns up to n samples, None at the end.

    Attributes:
      paced: True when ``read`` blocks in real time by itself (a microphone); otherwise the agent
        paces it when asked to run in real time.
      description: names the source in messages.
    """

    sample_rate = SAMPLE_RATE
    paced = False
    description = "audio"

    def read(self, n: int) -> np.ndarray | None:
        raise NotImplementedError

    def close(self) -> None:
        pass


class ArraySource(AudioSource):
    """A recording held in memory, read front to back."""

    def __init__(self, samples: np.ndarray, sample_rate: int = SAMPLE_RATE, description: str = "array"):
        self.samples = resample(np.asarray(samples, np.float32).reshape(-1), sample_rate)
        self.description = description
        self._pos = 0

    def read(self, n: int) -> np.ndarray | None:
        if self._pos >= len(self.samples):
            return None
        out = self.samples[self._pos:self._pos + n]
        self._pos += len(out)
        return out


class WavSource(ArraySource):
    """A WAV file (see ``read_wav``), resampled to 44.1 kHz."""

    def __init__(self, path: str | os.PathLike):
        samples, rate = read_wav(path)
        super().__init__(samples, rate, str(path))


class SimulatedAudio(AudioSource):
    """Background noise with whistles on demand (thread-safe), e.g. from the simulated examiner.

    Args:
      level: RMS of the background noise.
      colour: ``"white"`` or ``"pink"``.
      duration_s: the stream ends after this many seconds (None: never).
      seed: for the noise and the whistles' pitch wander.
    """

    def __init__(self, level: float = 0.01, colour: str = "white", duration_s: float | None = None, seed: int = 0):
        self.level, self.colour = level, colour
        self.total = None if duration_s is None else int(round(duration_s * SAMPLE_RATE))
        self.description = "simulated audio"
        self._rng = np.random.default_rng(seed)
        self._lock = threading.Lock()
        self._pending = np.zeros(0, np.float32)
        self._pos = 0

    def whistle(self, kind: Whistle | str | float = Whistle.SHORT, frequency_hz: float = 2000.0, amplitude: float = 0.3) -> None:
        """Queue a whistle to start at the next read: short (0.4 s), long (1.5 s) or a duration in seconds."""
        if isinstance(kind, str):
            kind = Whistle[kind.upper()]
        duration = {Whistle.SHORT: 0.4, Whistle.LONG: 1.5}.get(kind, kind) if isinstance(kind, Whistle) else float(kind)
        with self._lock:
            tone = whistle_tone(duration, frequency_hz, amplitude, rng=self._rng)
            self._pending = np.concatenate([self._pending, tone, np.zeros(int(0.3 * SAMPLE_RATE), np.float32)])

    def read(self, n: int) -> np.ndarray | None:
        with self._lock:
            if self.total is not None:
                n = min(n, self.total - self._pos)
                if n <= 0:
                    return None
            out = noise(n, self.level, self.colour, self._rng)
            k = min(n, len(self._pending))
            out[:k] += self._pending[:k]
            self._pending = self._pending[k:]
            self._pos += n
        return out


class MicrophoneSource(AudioSource):
    """The default (or a given) input device through the optional package ``sounddevice``.

    Raises:
      InputError: ``sounddevice`` is not installed or the device cannot be opened.
    """

    paced = True

    def __init__(self, device: int | str | None = None):
        try:
            import sounddevice
        except (ImportError, OSError) as e:
            raise InputError(f"microphone input needs the optional package sounddevice (pip install sounddevice): {e}") from None
        try:
            self._stream = sounddevice.InputStream(samplerate=SAMPLE_RATE, channels=1, dtype="float32", device=device)
            self._stream.start()
        except Exception as e:
            raise InputError(f"microphone {device if device is not None else '(default)'}: cannot open ({e})") from None
        self.description = f"microphone {device if device is not None else '(default)'}"

    def read(self, n: int) -> np.ndarray | None:
        data, _overflowed = self._stream.read(n)
        return np.asarray(data[:, 0], np.float32)

    def close(self) -> None:
        self._stream.stop()
        self._stream.close()


def open_audio(source) -> AudioSource:
    """An ``AudioSource`` for a WAV path, ``"mic"`` / ``"mic:DEVICE"``, ``"sim"`` or an ``AudioSource``."""
    if isinstance(source, AudioSource):
        return source
    if isinstance(source, str) and (source == "mic" or source.startswith("mic:")):
        device = source[4:] or None
        return MicrophoneSource(int(device) if device and device.isdigit() else device)
    if isinstance(source, str) and source == "sim":
        return SimulatedAudio()
    if isinstance(source, (str, os.PathLike)):
        return WavSource(source)
    raise InputError(f"whistle: unknown audio source {source!r}")


class WhistleAgent(Agent):
    """Reads audio, runs the detector and writes each ``WhistleEvent`` to ``whistle``.

    Readers that must not miss a whistle list ``whistle`` in their ``events``.

    Args:
      source: an ``AudioSource`` or what ``open_audio`` accepts.
      config: the detector's settings.
      name: the agent's name.
      output: the block to write.
      chunk: samples read per step.
      realtime: pace a non-paced source at its sample rate (default True); False reads as fast as it can.
      stops_system: ask the system to stop when the audio ends.
    """

    def __init__(self, source, config: WhistleConfig = WhistleConfig(), *, name: str = "whistle",
                 output: str = "whistle", chunk: int = 4096, realtime: bool = True, stops_system: bool = False):
        super().__init__(name, stops_system=stops_system)
        self.source = open_audio(source)
        self.detector = WhistleDetector(config)
        self.output = output
        self.chunk = chunk
        self.realtime = realtime and not self.source.paced
        self.detected: list[WhistleEvent] = []
        self._samples = 0
        self._t0: float | None = None

    def step(self, wake: Wake) -> None:
        if self.realtime:
            now = time.monotonic()
            if self._t0 is None:
                self._t0 = now
            if self.sleep(self._t0 + self._samples / self.source.sample_rate - now):
                return
        samples = self.source.read(self.chunk)
        if samples is None:
            self._emit(self.detector.flush())
            raise StopAgent(f"{self.source.description}: audio ended after {self._samples / self.source.sample_rate:.1f} s")
        self._samples += len(samples)
        self._emit(self.detector.push(samples))

    def _emit(self, events: Sequence[WhistleEvent]) -> None:
        for event in events:
            self.detected.append(event)
            self.write(self.output, event)

    def teardown(self) -> None:
        self.source.close()
