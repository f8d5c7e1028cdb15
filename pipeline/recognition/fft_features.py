"""Robot-agnostic FFT features of kinematics, and the classic classifiers that read them.

The paper classifies surgemes across robots from the magnitudes of the Fourier coefficients of
each kinematic signal. For a stretch of ``n`` frames of the D = 14 signals ``x_d`` (a whole
surgeme segment, or the causal window that ends at one frame), resampled to ``N`` points
evenly spread over the stretch (linear interpolation) with the mean removed:

    F[d, k] = (1 / N) * | sum_{m=0}^{N-1} (x_d[m] - mean(x_d)) * exp(-2 pi i k m / N) |,
    k = 1 .. K

D x K features per stretch (``K = 8``). What that buys: the magnitude forgets where a motion
happens (the mean, i.e. the robot's base frame and mount, is dropped) and when in the stretch
(a time shift only turns the phase), and resampling to ``N`` points forgets the stretch's
duration (a robot that moves slower gives the same shape). What it keeps: the shape and size
of each signal's excursion, in that robot's units.

Segment-wise: one feature vector per true surgeme segment (its label). Frame-wise: one per
frame, from the causal window of the last ``window`` frames (1 s at 50 Hz), with that frame's
label; no look-ahead.
"""

from __future__ import annotations

import numpy as np

K_COEFFS = 8
N_SAMPLES = 32
WINDOW = 50
CLASSIFIERS = ("rf", "svm", "mlp")


def fft_magnitudes(stretch: np.ndarray, *, k: int = K_COEFFS, n: int = N_SAMPLES) -> np.ndarray:
    """(n_frames, D) signals -> (D * k,) float32: ``F[d, 1..k]`` (module docstring), d-major."""
    s = np.asarray(stretch, np.float64)
    if s.ndim != 2 or len(s) < 2:
        raise ValueError(f"need a (frames >= 2, D) stretch, got {s.shape}")
    u = np.linspace(0.0, 1.0, n)
    src = np.linspace(0.0, 1.0, len(s))
    r = np.stack([np.interp(u, src, s[:, d]) for d in range(s.shape[1])], axis=1)
    r -= r.mean(axis=0)
    mag = np.abs(np.fft.rfft(r, axis=0))[1:k + 1] / n       # (k, D)
    return mag.T.reshape(-1).astype(np.float32)


def segment_features(x: np.ndarray, t: np.ndarray, segments: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """One trial's segments ((S, 4): label, arm, start s, end s) -> (features (S', D*K), labels (S',)),
    skipping segments shorter than two frames."""
    t = np.asarray(t, float)
    feats, labels = [], []
    for label, _, start, end in np.asarray(segments, float):
        idx = np.nonzero((t >= start) & (t < end))[0]
        if len(idx) < 2:
            continue
        feats.append(fft_magnitudes(x[idx[0]:idx[-1] + 1]))
        labels.append(int(label))
    width = np.asarray(x).shape[1] * K_COEFFS
    return np.asarray(feats, np.float32).reshape(-1, width), np.asarray(labels, np.int64)


def frame_features(x: np.ndarray, y: np.ndarray, *, stride: int = 5, window: int = WINDOW) -> tuple[np.ndarray, np.ndarray]:
    """Frames ``window - 1, window - 1 + stride, ...`` of one trial -> (features (F, D*K) from the
    causal window ending at each frame, without resampling (``n = window``), their labels (F,))."""
    x = np.asarray(x)
    ends = np.arange(window - 1, len(x), stride)
    feats = [fft_magnitudes(x[e - window + 1:e + 1], n=window) for e in ends]
    width = x.shape[1] * K_COEFFS
    return np.asarray(feats, np.float32).reshape(-1, width), np.asarray(y, np.int64)[ends]


def make_classifier(name: str, seed: int):
    """A scikit-learn classifier for the features: ``rf`` (random forest, 300 trees), ``svm``
    (RBF SVM, C = 10, on standardised features), ``mlp`` (one hidden layer of 128, standardised,
    early stopping). Deterministic for ``seed``; single-threaded."""
    from sklearn.ensemble import RandomForestClassifier
    from sklearn.neural_network import MLPClassifier
    from sklearn.pipeline import make_pipeline
    from sklearn.preprocessing import StandardScaler
    from sklearn.svm import SVC

    if name == "rf":
        return RandomForestClassifier(n_estimators=300, random_state=seed, n_jobs=1)
    if name == "svm":
        return make_pipeline(StandardScaler(), SVC(C=10.0, gamma="scale"))
    if name == "mlp":
        return make_pipeline(StandardScaler(), MLPClassifier(hidden_layer_sizes=(128,), max_iter=400,
                                                             early_stopping=True, random_state=seed))
    raise ValueError(f"unknown classifier {name!r}; choose from {', '.join(CLASSIFIERS)}")
