"""The deployed policy of a run directory exported as dependency-free C (a header and a source) or as ONNX.

Both compute what :class:`sadp_mf.policy.DeployedPolicy` computes, from the same folded weights
(:attr:`DeployedPolicy.layers`: the input scaling folded into the first layer, the centring into the last bias):

    u = bound * tanh(W_L' act(... act(W_1' x + b_1) ...) + b_L),   x = [psi, r] (rad, rad/s), u: rudder (rad)

with the hidden activation relu, tanh, elu or softplus written as ``sadp_mf.policy`` evaluates it; the input
bound is applied inside by the tanh squashing, so |u| <= bound whatever x.

* C (``write_c``): ``NAME.c`` and ``NAME.h``; the weights as ``static const`` arrays, in double and in float;
  ``void sadp_policy(const double x[2], double u[1])`` and ``void sadp_policy_f(const float x[2], float u[1])``;
  no allocation (the layers' buffers are on the stack), no I/O, no global state (reentrant), only ``<math.h>``.
* ONNX (``write_onnx``): through ``torch.onnx``, in float64, input ``x`` (B, 2), output ``u`` (B, 1), checked
  with onnxruntime where it is installed (the optional extra ``[onnx]``).

Both carry the run's config digest (``sadp_mf.config.config_digest`` of DIR/config.yaml), the policy file's
SHA-256 and the input/output conventions: a comment in the C files, metadata properties in the ONNX model.
"""

from __future__ import annotations

import ctypes
import hashlib
import logging
import os
import re
import shutil
import subprocess
import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from sadp_mf.atomic import atomic_write
from sadp_mf.config import config_digest
from sadp_mf.errors import UserError
from sadp_mf.policy import POLICY_FILE, DeployedPolicy, load_file_policy
from sadp_mf.verify import load_run_config

if TYPE_CHECKING:  # torch and onnxruntime are imported where used
    import onnxruntime
    import torch

FORMATS = ("c", "onnx")
C_FUNCTION = "sadp_policy"  # the double variant; the float variant is C_FUNCTION + "_f"
ONNX_OPSET = 18
STATE_NAMES = ("psi, heading error [rad]", "r, yaw rate [rad/s]")  # the AUV's state order


@dataclass(frozen=True)
class Source:
    """What an export reads from a run directory.

    Attributes:
        policy: the deployed policy (what the export must reproduce).
        policy_file: the safetensors file it was read from; policy_sha256: that file's SHA-256.
        config_digest: ``config_digest`` of DIR/config.yaml.
        box_low, box_high: (n,) the corners of the problem's state box Omega (``problem.omega_low/high``).
    """

    policy: DeployedPolicy
    policy_file: Path
    policy_sha256: str
    config_digest: str
    box_low: np.ndarray
    box_high: np.ndarray

    @property
    def widths(self) -> list[int]:
        """[n_in, hidden..., n_out], e.g. [2, 64, 64, 1]."""
        layers = self.policy.layers
        return [layers[0][0].shape[0], *(Wt.shape[1] for Wt, _ in layers)]

    def conventions(self) -> dict[str, str]:
        """The policy's input/output conventions and provenance, as written into every export."""
        n_in, n_out = self.widths[0], self.widths[-1]
        names = STATE_NAMES if n_in == len(STATE_NAMES) else tuple(f"state {i}" for i in range(n_in))
        corners = zip(self.box_low, self.box_high, strict=True)
        box = ", ".join(f"{lo:g} <= x[{i}] <= {hi:g}" for i, (lo, hi) in enumerate(corners))
        bound = ", ".join(f"|u[{j}]| <= {float(b)!r}" for j, b in enumerate(self.policy.bound))
        outs = "u[0]" if n_out == 1 else f"u[0..{n_out - 1}]"
        return {
            "producer": "sadp-mf export",
            "config_digest": self.config_digest,
            "policy_file": self.policy_file.name,
            "policy_sha256": self.policy_sha256,
            "network": "-".join(map(str, self.widths)) + f", hidden activation {self.policy.activation}",
            "input": "x: " + "; ".join(f"x[{i}] = {n}" for i, n in enumerate(names)) + " (unscaled: the input "
            "scaling is folded into the first layer)",
            "output": f"u: {outs} = rudder angle [rad] = bound * tanh(last layer), {bound} (the input "
            "bound is applied inside); u(0) = 0 (the centring is folded into the last bias)",
            "state_box": f"trained on {box}; outside it the network extrapolates",
            "reproduces": "sadp_mf.policy.load_policy(DIR) to rounding",
        }


def read_source(directory: str | Path) -> Source:
    """The policy and config digest of a finished run directory (DIR/policy.safetensors, DIR/config.yaml)."""
    directory = Path(directory)
    if not directory.is_dir():
        raise UserError(f"{directory}: run directory not found")
    cfg = load_run_config(directory)  # UserError without a valid config.yaml
    path = directory / POLICY_FILE
    policy = load_file_policy(path)  # UserError if missing or corrupt
    return Source(
        policy=policy,
        policy_file=path,
        policy_sha256=hashlib.sha256(path.read_bytes()).hexdigest(),
        config_digest=config_digest(cfg),
        box_low=np.asarray(cfg.problem.omega_low, dtype=np.float64),
        box_high=np.asarray(cfg.problem.omega_high, dtype=np.float64),
    )


def box_states(src: Source, n: int, seed: int = 0) -> np.ndarray:
    """(n, n_in) states drawn uniformly from the state box (seeded), for checks and benchmarks."""
    return np.random.default_rng(seed).uniform(src.box_low, src.box_high, size=(n, src.box_low.size))


# ----------------------------------------------------------------------------------------------------------------
# C


# per hidden activation, the C expression of act(z) in double and in float, as sadp_mf.policy evaluates it, NaN
# included: relu np.maximum(z, 0) (a NaN passes); elu where(z > 0, z, expm1(z)); softplus numpy's logaddexp(z, 0)
_C_ACT = {
    "relu": ("z < 0.0 ? 0.0 : z", "z < 0.0f ? 0.0f : z"),
    "tanh": ("tanh(z)", "tanhf(z)"),
    "elu": ("z > 0.0 ? z : expm1(z)", "z > 0.0f ? z : expm1f(z)"),
    "softplus": ("z > 0.0 ? z + log1p(exp(-z)) : log1p(exp(z))", "z > 0.0f ? z + log1pf(expf(-z)) : log1pf(expf(z))"),
}


def _c_array(name: str, a: np.ndarray, ctype: str) -> str:
    """A ``static const`` C array of ``a`` (1-D or 2-D), each value written so that it reads back exactly."""
    if ctype == "float":
        a = a.astype(np.float32)
        lit = [f"{np.format_float_scientific(v, unique=True, trim='.')}f" for v in a.ravel()]  # shortest float32
    else:
        lit = [repr(float(v)) for v in a.ravel()]
    dims = "".join(f"[{d}]" for d in a.shape)
    if a.ndim == 1:
        rows = [", ".join(lit)]
    else:
        k = a.shape[1]
        rows = ["{" + ", ".join(lit[i * k : (i + 1) * k]) + "}" for i in range(a.shape[0])]
    body = ",\n    ".join(rows)
    return f"static const {ctype} {name}{dims} = {{\n    {body}\n}};\n"


def _c_function(src: Source, ctype: str, name: str, suffix: str) -> str:
    """The body of one variant: each layer as a += x_i * W'[i] sweep over its outputs (vectorisable without
    reassociation), into stack buffers; tanh squashing times the bound at the end."""
    layers = src.policy.layers
    act = _C_ACT[src.policy.activation][0 if ctype == "double" else 1]
    tanh = "tanh" if ctype == "double" else "tanhf"
    n_in, n_out = src.widths[0], src.widths[-1]
    lines = [f"void {name}(const {ctype} x[{n_in}], {ctype} u[{n_out}])", "{"]
    hidden = src.widths[1:-1]
    for k, h in enumerate(hidden):
        lines.append(f"    {ctype} h{k}[{h}];")
    lines += [f"    {ctype} y[{n_out}];", *([f"    {ctype} z;"] if hidden else []), "    int i, j;"]
    inputs = ["x", *(f"h{k}" for k in range(len(hidden)))]
    outputs = [*(f"h{k}" for k in range(len(hidden))), "y"]
    for k, (Wt, _) in enumerate(layers):
        d_in, d_out = Wt.shape
        a, o = inputs[k], outputs[k]
        lines += [
            f"    /* layer {k}: {o} = {'act' if k < len(hidden) else ''}({a} W{k} + B{k}), ({d_in}) -> ({d_out}) */",
            f"    for (j = 0; j < {d_out}; ++j) {o}[j] = 0;",
            f"    for (i = 0; i < {d_in}; ++i) {{",
            f"        const {ctype} a = {a}[i];",
            f"        for (j = 0; j < {d_out}; ++j) {o}[j] += a * W{k}{suffix}[i][j];",
            "    }",
            f"    for (j = 0; j < {d_out}; ++j) {o}[j] += B{k}{suffix}[j];",
        ]
        if k < len(hidden):
            lines.append(f"    for (j = 0; j < {d_out}; ++j) {{ z = {o}[j]; {o}[j] = {act}; }}")
    lines += [f"    for (j = 0; j < {n_out}; ++j) u[j] = BOUND{suffix}[j] * {tanh}(y[j]);", "}", ""]
    return "\n".join(lines)


def c_files(src: Source, stem: str = C_FUNCTION) -> tuple[str, str]:
    """The header and source text of the C export (``stem``.h is included by the source)."""
    conv = src.conventions()
    n_in, n_out = src.widths[0], src.widths[-1]
    comment = "\n".join(f" * {k}: {v}" for k, v in conv.items())
    guard = "SADP_" + re.sub(r"[^A-Za-z0-9_]", "_", stem).upper() + "_H"  # any file name gives a valid macro
    doc = (
        f"/* {stem}: the deployed SADP policy as dependency-free C, generated by sadp-mf export.\n"
        f"{comment}\n"
        f" * functions: {C_FUNCTION}(const double x[{n_in}], double u[{n_out}]) (double weights) and\n"
        f" *   {C_FUNCTION}_f(const float x[{n_in}], float u[{n_out}]) (float weights); reentrant, no allocation,\n"
        " *   no I/O; C99 or later (C++ too), link with -lm.\n */\n"
    )
    header = (
        f"{doc}#ifndef {guard}\n#define {guard}\n\n"
        f'#define SADP_POLICY_CONFIG_DIGEST "{src.config_digest}"\n'
        f"#define SADP_POLICY_N_IN {n_in}\n#define SADP_POLICY_N_OUT {n_out}\n\n"
        '#ifdef __cplusplus\nextern "C" {\n#endif\n\n'
        f"void {C_FUNCTION}(const double x[{n_in}], double u[{n_out}]);\n"
        f"void {C_FUNCTION}_f(const float x[{n_in}], float u[{n_out}]);\n\n"
        "#ifdef __cplusplus\n}\n#endif\n\n"
        f"#endif /* {guard} */\n"
    )
    arrays = []
    for ctype, suffix in (("double", ""), ("float", "_F")):
        for k, (Wt, b) in enumerate(src.policy.layers):
            arrays.append(_c_array(f"W{k}{suffix}", Wt, ctype))  # (in, out): row i holds input i's weights
            arrays.append(_c_array(f"B{k}{suffix}", b, ctype))
        arrays.append(_c_array(f"BOUND{suffix}", src.policy.bound, ctype))
    source = (
        f'{doc}#include <math.h>\n\n#include "{stem}.h"\n\n'
        + "\n".join(arrays)
        + "\n"
        + _c_function(src, "double", C_FUNCTION, "")
        + "\n"
        + _c_function(src, "float", f"{C_FUNCTION}_f", "_F")
    )
    return header, source


def write_c(src: Source, out: Path, *, force: bool = False) -> list[Path]:
    """Write ``out`` (a .c file) and the header beside it (same stem, .h); returns both paths."""
    out = Path(out)
    if out.suffix != ".c":
        raise UserError(f"--out {out}: the C export is a source file NAME.c (its header NAME.h is written beside it)")
    paths = [out, out.with_suffix(".h")]
    _refuse_existing(paths, force)
    header, source = c_files(src, out.stem)
    out.parent.mkdir(parents=True, exist_ok=True)
    atomic_write(paths[1], lambda tmp: Path(tmp).write_text(header))
    atomic_write(paths[0], lambda tmp: Path(tmp).write_text(source))
    return paths


def c_compiler() -> str | None:
    """The machine's C compiler: $CC, else cc, gcc or clang on PATH; None if there is none."""
    for name in (os.environ.get("CC"), "cc", "gcc", "clang"):
        if name and shutil.which(name):
            return shutil.which(name)
    return None


def compile_c(sources: list[Path], out: Path, *, flags: tuple[str, ...] = ("-O2",), shared: bool = False) -> Path:
    """Compile C sources into an executable (or a shared library) ``out`` with the machine's compiler.

    Raises:
        RuntimeError: no C compiler, or the compilation failed (its messages attached).
    """
    cc = c_compiler()
    if cc is None:
        raise RuntimeError("no C compiler (set CC, or install cc/gcc/clang)")
    cmd = [cc, *flags, *(["-shared", "-fPIC"] if shared else []), "-o", str(out), *map(str, sources), "-lm"]
    done = subprocess.run(cmd, capture_output=True, text=True)
    if done.returncode != 0:
        raise RuntimeError(f"{' '.join(cmd)} failed:\n{done.stderr}")
    return out


class CPolicy:
    """The exported C policy through ctypes: a callable (B, n_in) -> (B, n_out) like ``load_policy``'s, one C
    call per state; ``precision`` picks ``sadp_policy`` (double) or ``sadp_policy_f`` (float)."""

    def __init__(self, library: Path, n_in: int, n_out: int, precision: str = "double") -> None:
        self._lib = ctypes.CDLL(str(library))
        ctype = {"double": ctypes.c_double, "float": ctypes.c_float}[precision]
        self._fn = getattr(self._lib, C_FUNCTION if precision == "double" else f"{C_FUNCTION}_f")
        self._fn.argtypes = [ctypes.POINTER(ctype), ctypes.POINTER(ctype)]
        self._fn.restype = None
        self._dtype = np.float64 if precision == "double" else np.float32
        self._x = (ctype * n_in)()  # the call's argument buffers, reused
        self._u = (ctype * n_out)()
        self.n_in, self.n_out = n_in, n_out

    def one(self, x: np.ndarray) -> np.ndarray:
        """One call at batch 1: x (n_in,) -> u (n_out,)."""
        self._x[:] = [float(v) for v in x]
        self._fn(self._x, self._u)
        return np.array(self._u[:], dtype=np.float64)

    def __call__(self, x) -> np.ndarray:
        """x: (B, n_in) or (n_in,) -> u: (B, n_out), float64."""
        z = np.atleast_2d(np.asarray(x, dtype=self._dtype))
        return np.stack([self.one(row) for row in z])


# ----------------------------------------------------------------------------------------------------------------
# ONNX


def torch_module(src: Source) -> torch.nn.Module:
    """The deployed policy as a float64 torch module (B, n_in) -> (B, n_out), built from the folded weights, with
    each activation in the primitive operators onnxruntime implements in double (Elu and Softplus it does not)."""
    import torch  # torch (seconds to import) only for ONNX: the C export and a user's mistake never load it
    from torch import nn

    class Act(nn.Module):
        def __init__(self, kind: str):
            super().__init__()
            self.kind = kind

        def forward(self, z: torch.Tensor) -> torch.Tensor:
            if self.kind == "relu":
                return torch.relu(z)
            if self.kind == "tanh":
                return torch.tanh(z)
            if self.kind == "elu":  # where(z > 0, z, expm1(min(z, 0))), expm1 as exp - 1 (ONNX has no Expm1)
                return torch.where(z > 0, z, torch.exp(torch.clamp(z, max=0.0)) - 1.0)
            return torch.clamp(z, min=0.0) + torch.log(1.0 + torch.exp(-torch.abs(z)))  # softplus = logaddexp(z, 0)

    class Policy(nn.Module):
        def __init__(self):
            super().__init__()
            mods: list[nn.Module] = []
            layers = src.policy.layers
            for k, (Wt, b) in enumerate(layers):
                lin = nn.Linear(*Wt.shape, dtype=torch.float64)
                with torch.no_grad():
                    lin.weight.copy_(torch.from_numpy(Wt.T.copy()))
                    lin.bias.copy_(torch.from_numpy(b.copy()))
                mods.append(lin)
                if k < len(layers) - 1:
                    mods.append(Act(src.policy.activation))
            self.net = nn.Sequential(*mods)
            self.register_buffer("bound", torch.from_numpy(src.policy.bound.astype(np.float64)))

        def forward(self, x: torch.Tensor) -> torch.Tensor:
            return self.bound * torch.tanh(self.net(x))

    return Policy().eval()


def onnx_bytes(src: Source) -> bytes:
    """The serialised ONNX model (float64, input ``x`` (B, n_in), output ``u`` (B, n_out), batch dynamic), the
    conventions as metadata properties and the doc string."""
    import torch  # only for ONNX, as in torch_module

    module = torch_module(src)
    example = torch.zeros(2, src.widths[0], dtype=torch.float64)
    log = logging.getLogger("torch.onnx")  # it logs a warning per missing optional operator library
    level = log.level
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        log.setLevel(logging.ERROR)
        try:
            program = torch.onnx.export(
                module,
                (example,),
                dynamo=True,
                input_names=["x"],
                output_names=["u"],
                dynamic_shapes=({0: torch.export.Dim("batch")},),
                opset_version=ONNX_OPSET,
                verbose=False,
            )
        finally:
            log.setLevel(level)
    model = program.model_proto
    conv = src.conventions()
    model.doc_string = "; ".join(f"{k}: {v}" for k, v in conv.items())
    del model.metadata_props[:]
    for k, v in conv.items():
        entry = model.metadata_props.add()
        entry.key, entry.value = k, v
    return model.SerializeToString()


def onnx_session(model: bytes | Path) -> onnxruntime.InferenceSession:
    """An onnxruntime session of a model (CPU, one thread: a control loop's setting)."""
    import onnxruntime as ort  # the optional [onnx] extra

    options = ort.SessionOptions()
    options.intra_op_num_threads = options.inter_op_num_threads = 1
    data = model if isinstance(model, bytes) else Path(model).read_bytes()
    return ort.InferenceSession(data, options, providers=["CPUExecutionProvider"])


def onnx_check(model: bytes | Path, src: Source, n: int = 10_000) -> float:
    """Max |u_onnx - u_load_policy| over ``n`` states of the box (onnxruntime, one batch)."""
    x = box_states(src, n)
    u = onnx_session(model).run(["u"], {"x": x})[0]
    return float(np.max(np.abs(u - src.policy(x))))


def onnxruntime_available() -> bool:
    try:
        import onnxruntime  # noqa: F401  # the optional [onnx] extra: is it installed?
    except ImportError:
        return False
    return True


ONNX_TOL = 1e-6  # the agreement an ONNX export must show with load_policy


def write_onnx(src: Source, out: Path, *, force: bool = False) -> tuple[Path, float | None]:
    """Write the ONNX model to ``out`` (.onnx); returns the path and the max deviation from ``load_policy`` on
    10,000 states of the box (None without onnxruntime).

    Raises:
        UserError: a wrong suffix, an existing file without ``force``, torch's ONNX exporter missing (the
            ``[onnx]`` extra), or a model that disagrees with load_policy by more than ONNX_TOL.
    """
    out = Path(out)
    if out.suffix != ".onnx":
        raise UserError(f"--out {out}: the ONNX export is a file NAME.onnx")
    _refuse_existing([out], force)
    try:
        data = onnx_bytes(src)
    except ImportError as e:
        raise UserError(f"export --format onnx needs the [onnx] extra (pip install 'sadp-mf[onnx]'): {e}") from None
    err = onnx_check(data, src) if onnxruntime_available() else None
    if err is not None and not err <= ONNX_TOL:
        raise UserError(f"{out}: the ONNX model deviates from the policy by {err:.3g} > {ONNX_TOL:g}; not written")
    out.parent.mkdir(parents=True, exist_ok=True)
    atomic_write(out, lambda tmp: Path(tmp).write_bytes(data))
    return out, err


# ----------------------------------------------------------------------------------------------------------------


def _refuse_existing(paths: list[Path], force: bool) -> None:
    for p in paths:
        if p.is_dir():
            raise UserError(f"{p}: is a directory")
        if p.exists() and not force:
            raise UserError(f"{p}: file exists; pass --force to overwrite it")


def export_policy(directory: str | Path, fmt: str, out: str | Path, *, force: bool = False) -> dict:
    """``sadp-mf export``: the run's policy as C or ONNX. Returns a summary (files, digest, network, and for
    ONNX the checked max deviation from load_policy)."""
    if fmt not in FORMATS:
        raise UserError(f"--format {fmt!r}: expected one of {', '.join(FORMATS)}")
    src = read_source(directory)
    summary: dict = {"format": fmt, "config_digest": src.config_digest, "network": src.conventions()["network"]}
    if fmt == "c":
        summary["files"] = [str(p) for p in write_c(src, Path(out), force=force)]
    else:
        path, err = write_onnx(src, Path(out), force=force)
        summary["files"] = [str(path)]
        summary["onnxruntime_max_abs_error"] = err
        if err is None:
            summary["note"] = "onnxruntime is not installed: the model was not checked"
    return summary
