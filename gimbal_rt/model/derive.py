"""Symbolic Lagrange derivation of the gimbal model and generation of its fast code.

Owns the derivation of B(q), C(q, qd) and g(q) (thesis Eq 2.1-2.18, Appendix A) with sympy and
the writing of ``_generated.py``, the scalar code the rest of the model calls, and of
``_regressor.py``, the identification regressor Y(q, qd, qdd) of the same derivation in the
standard (barycentric) parameters (``derive_regressor``). Run
``python -m gimbal_rt.model.derive --write`` (``make derive``) to regenerate both; ``--check``
exits 1 if a shipped file differs from a fresh derivation. Must not be imported on the 1 kHz
path (it imports sympy, a development dependency).

How: every entry is expanded into a polynomial in s_i = sin(q_i), c_i = cos(q_i) whose
coefficients are expressions of the parameters only, and reduced modulo s_i^2 + c_i^2 = 1 into a
canonical form (this is what removes q1 from B: joint 1 turns about gravity). The generated
code therefore has two stages: ``coefficients(p)`` computes every parameter-only coefficient once
per parameter set, and the per-call functions evaluate short trigonometric polynomials with
them. Derivatives of B for the Christoffel symbols (Eq 2.15) are taken exactly on the
polynomial form (d s_i/dq_i = c_i, d c_i/dq_i = -s_i).

Note on Eq 2.15: the thesis prints c_ijk = 1/2 (db_ij/dq_k + db_ik/dq_j + db_jk/dq_i); the last
sign must be minus (Appendix A's ``cijk`` has it right, and only the minus makes dB/dt - 2C skew).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import sympy as sp

GENERATED = Path(__file__).with_name("_generated.py")
REGRESSOR = Path(__file__).with_name("_regressor.py")

S = sp.symbols("s1 s2 s3", real=True)
Cs = sp.symbols("c1 c2 c3", real=True)
QD = sp.symbols("qd1 qd2 qd3", real=True)
TRIG = (S[0], Cs[0], S[1], Cs[1], S[2], Cs[2])

# Parameter symbols, in the order of GimbalParams.as_vector().
PARAM_NAMES = [
    f"{name}{i}" for i in (1, 2, 3) for name in ("m", "cx", "cy", "cz", "ixx", "iyy", "izz", "ixz")
] + ["fv", "g0"]
P = {name: sp.Symbol(name, real=True) for name in PARAM_NAMES}


def _dh(s: sp.Expr, c: sp.Expr, alpha: float) -> sp.Matrix:
    """Rotation part of the DH transform (Eq 2.1) with theta given by its sine and cosine."""
    ca, sa = sp.nsimplify(round(float(sp.cos(alpha)))), sp.nsimplify(round(float(sp.sin(alpha))))
    return sp.Matrix([[c, -s * ca, s * sa], [s, c * ca, -c * sa], [0, sa, ca]])


def rotations() -> tuple[sp.Matrix, sp.Matrix, sp.Matrix]:
    """R01, R02, R03 in terms of s_i, c_i (Table 2.1: theta = q1 + pi/2, q2 - pi/2, q3)."""
    # sin(q + pi/2) = c, cos(q + pi/2) = -s; sin(q - pi/2) = -c, cos(q - pi/2) = s
    r01 = _dh(Cs[0], -S[0], sp.pi / 2)
    r12 = _dh(-Cs[1], S[1], -sp.pi / 2)
    r23 = _dh(S[2], Cs[2], 0)
    r02 = r01 * r12
    return r01, r02, r02 * r23


def _reduce(expr: sp.Expr) -> sp.Expr:
    """Canonical form of a trigonometric polynomial modulo s_i^2 + c_i^2 = 1 (c^2 -> 1 - s^2)."""
    poly = sp.Poly(sp.expand(expr), *TRIG)
    out = sp.Integer(0)
    for monom, coeff in poly.terms():
        term = coeff
        for k, power in enumerate(monom):
            sym = TRIG[k]
            if k % 2 == 1 and power >= 2:  # cosine: c^(2n+r) = (1 - s^2)^n c^r
                term *= (1 - TRIG[k - 1] ** 2) ** (power // 2) * sym ** (power % 2)
            else:
                term *= sym**power
        out += term
    poly2 = sp.Poly(sp.expand(out), *TRIG)
    return sum(
        (sp.factor_terms(sp.expand(c)) * sp.prod([t**e for t, e in zip(TRIG, m, strict=True)])
         for m, c in poly2.terms()),
        sp.Integer(0),
    )


def _dq(expr: sp.Expr, i: int) -> sp.Expr:
    """Exact derivative with respect to q_i of a polynomial in s_i, c_i."""
    return sp.diff(expr, S[i]) * Cs[i] - sp.diff(expr, Cs[i]) * S[i]


def derive() -> dict[str, list[sp.Expr]]:
    """B (upper triangle), C (row-major), g, FK (R03 row-major), V, as reduced polynomials."""
    r01, r02, r03 = rotations()
    z0 = sp.Matrix([0, 0, 1])
    z = [z0, r01 * z0, r02 * z0]
    rots = [r01, r02, r03]
    b = sp.zeros(3, 3)
    gvec = sp.Matrix([0, 0, P["g0"]])
    v = sp.Integer(0)
    for i in range(3):
        n = str(i + 1)
        m = P["m" + n]
        com = rots[i] * sp.Matrix([P["cx" + n], P["cy" + n], P["cz" + n]])  # Eq 2.12
        inertia = sp.Matrix([[P["ixx" + n], 0, -P["ixz" + n]],
                             [0, P["iyy" + n], 0],
                             [-P["ixz" + n], 0, P["izz" + n]]])
        jp = sp.zeros(3, 3)
        jo = sp.zeros(3, 3)
        for j in range(i + 1):
            jp[:, j] = z[j].cross(com)  # Eq 2.9 (all joint origins coincide)
            jo[:, j] = z[j]  # Eq 2.13
        b += m * jp.T * jp + jo.T * rots[i] * inertia * rots[i].T * jo  # Eq 2.6
        v += -m * (gvec.T * com)[0]  # g0 along +z0 (z0 points down)
    bred = [[_reduce(b[i, j]) for j in range(3)] for i in range(3)]
    db = [[[_dq(bred[i][j], k) for k in range(3)] for j in range(3)] for i in range(3)]
    cmat: list[sp.Expr] = []
    for i in range(3):
        for j in range(3):
            cij = sp.Integer(0)
            for k in range(3):
                # Eq 2.15 with the sign of Appendix A: 1/2 (db_ij/dq_k + db_ik/dq_j - db_jk/dq_i)
                cijk = sp.Rational(1, 2) * (db[i][j][k] + db[i][k][j] - db[j][k][i])
                cij += _reduce(cijk) * QD[k]
            cmat.append(sp.expand(cij))
    vred = _reduce(v)
    g = [_reduce(_dq(vred, i)) for i in range(3)]  # g = dV/dq (Eq 2.16-2.17)
    fk = [_reduce(r03[i, j]) for i in range(3) for j in range(3)]
    return {
        "B": [bred[0][0], bred[0][1], bred[0][2], bred[1][1], bred[1][2], bred[2][2]],
        "C": cmat,
        "g": g,
        "V": [vred],
        "FK": fk,
    }


class _Coefficients:
    """Collects the parameter-only coefficients of all expressions into numbered constants."""

    def __init__(self) -> None:
        self.exprs: list[sp.Expr] = []
        self.index: dict[sp.Expr, int] = {}

    def const(self, coeff: sp.Expr) -> sp.Expr:
        if coeff.is_number:
            return coeff
        neg = coeff.could_extract_minus_sign()
        key = sp.expand(-coeff if neg else coeff)
        if key not in self.index:
            self.index[key] = len(self.exprs)
            self.exprs.append(key)
        k = sp.Symbol(f"k{self.index[key]}")
        return -k if neg else k

    def rewrite(self, expr: sp.Expr, extra: tuple[sp.Symbol, ...] = ()) -> sp.Expr:
        poly = sp.Poly(sp.expand(expr), *TRIG, *extra)
        out = sp.Integer(0)
        for monom, coeff in poly.terms():
            out += self.const(coeff) * sp.prod(
                [t**e for t, e in zip((*TRIG, *extra), monom, strict=True)])
        return out


def _emit(name: str, args: str, outputs: list[sp.Expr], tail: list[str] | None = None,
          ret: str | None = None) -> list[str]:
    reps, reduced = sp.cse(outputs, symbols=sp.numbered_symbols("x"), optimizations="basic")
    lines = [f"def {name}({args}):"]
    lines += [f"    {sym} = {sp.pycode(e, fully_qualified_modules=False)}" for sym, e in reps]
    outs = [sp.pycode(e, fully_qualified_modules=False) for e in reduced]
    if tail is None:
        lines.append(f"    return ({', '.join(outs)},)")
    else:
        lines += [f"    o{i} = {o}" for i, o in enumerate(outs)]
        lines += tail
        lines.append(f"    return {ret}")
    return lines + ["", ""]


def generate() -> str:
    """The text of ``_generated.py`` from a fresh derivation."""
    d = derive()
    coeffs = _Coefficients()
    b = [coeffs.rewrite(e) for e in d["B"]]
    c = [coeffs.rewrite(e, QD) for e in d["C"]]
    g = [coeffs.rewrite(e) for e in d["g"]]
    v = [coeffs.rewrite(e) for e in d["V"]]
    fv = sp.Symbol("fv")
    # C qd + F_v qd + g, the bias of Eq 2.5, from the parameter-form entries.
    h = [sp.expand(sum((d["C"][3 * i + j] * QD[j] for j in range(3)), sp.Integer(0)) + d["g"][i])
         for i in range(3)]
    h = [coeffs.rewrite(e, QD) + fv * QD[i] for i, e in enumerate(h)]
    trig = "    s1 = sin(q1); c1 = cos(q1); s2 = sin(q2); c2 = cos(q2); s3 = sin(q3); c3 = cos(q3)"
    unpack = "    (" + ", ".join(f"k{i}" for i in range(len(coeffs.exprs))) + ",) = k"
    out = [
        '"""Generated by gimbal_rt.model.derive from the Lagrange derivation: do not edit.',
        "",
        "Regenerate with ``make derive``; tests/test_model_derivation.py checks this file equals a",
        "fresh derivation. ``k`` is the tuple returned by ``coefficients(p)``, ``p`` the tuple of",
        "GimbalParams.as_vector().",
        '"""',
        "# ruff: noqa",
        "# mypy: ignore-errors",
        "from math import cos, sin",
        "",
        "",
    ]
    out += [
        "def coefficients(p):",
        "    (" + ", ".join(PARAM_NAMES) + ",) = p",
    ]
    creps, cred = sp.cse(coeffs.exprs, symbols=sp.numbered_symbols("y"))
    out += [f"    {sym} = {sp.pycode(e)}" for sym, e in creps]
    out += ["    return (" + ", ".join(sp.pycode(e) for e in cred) + ",)", "", ""]

    def body(name: str, args: str, exprs: list[sp.Expr], pre: str = trig, **kw: object) -> None:
        lines = _emit(name, args, exprs, **kw)  # type: ignore[arg-type]
        out.extend([lines[0], pre, unpack] + lines[1:])

    body("mass_matrix", "q1, q2, q3, k", b)
    body("coriolis_matrix", "q1, q2, q3, qd1, qd2, qd3, k", c)
    body("gravity", "q1, q2, q3, k", g)
    body("potential", "q1, q2, q3, k", v)
    body("rotation03", "q1, q2, q3", d["FK"], pre=trig.replace("    ", "    ", 1))
    # Forward dynamics (Eq 2.5): B qdd = tau - h solved by Cramer's rule on the symmetric B.
    solve = [
        "    r1 = t1 - o6; r2 = t2 - o7; r3 = t3 - o8",
        "    a11 = o3 * o5 - o4 * o4; a12 = o2 * o4 - o1 * o5; a13 = o1 * o4 - o2 * o3",
        "    a22 = o0 * o5 - o2 * o2; a23 = o1 * o2 - o0 * o4; a33 = o0 * o3 - o1 * o1",
        "    inv = 1.0 / (o0 * a11 + o1 * a12 + o2 * a13)",
        "    return ((a11 * r1 + a12 * r2 + a13 * r3) * inv,",
        "            (a12 * r1 + a22 * r2 + a23 * r3) * inv,",
        "            (a13 * r1 + a23 * r2 + a33 * r3) * inv)",
    ]
    lines = _emit("forward_dynamics", "q1, q2, q3, qd1, qd2, qd3, t1, t2, t3", b + h,
                  tail=[], ret="")
    lines = lines[:-3] + solve + ["", ""]
    # The coefficients are bound once in a closure: reading closure cells is cheaper than
    # unpacking the tuple at every evaluation (the plant makes eight per 1 ms step).
    out += ["def make_forward_dynamics(k, fv):", unpack,
            "    def forward_dynamics_bound(q1, q2, q3, qd1, qd2, qd3, t1, t2, t3):",
            "    " + trig]
    out += ["    " + line if line else line for line in lines[1:-2]]
    out += ["    return forward_dynamics_bound", "", ""]
    text = "\n".join(out).rstrip() + "\n"
    text = _drop_unused_trig(text, trig.strip())
    # rotation03 takes no coefficients
    return text.replace("def rotation03(q1, q2, q3):\n" + trig + "\n" + unpack + "\n",
                        "def rotation03(q1, q2, q3):\n" + trig + "\n")


def _drop_unused_trig(text: str, trig: str) -> str:
    """Evaluate only the sines and cosines a function uses (B does not depend on q1, so most
    functions never need sin q1, cos q1: two libm calls saved per evaluation)."""
    import re

    blocks = re.split(r"(?m)^(?=def )", text)
    out = []
    for block in blocks:
        if trig in block:
            body = block.replace(trig, "")
            used = [part for part in trig.split("; ")
                    if re.search(rf"\b{part.split(' = ')[0]}\b", body)]
            block = block.replace(trig, "; ".join(used)) if used else re.sub(
                rf"(?m)^ *{re.escape(trig)}\n", "", block)
        out.append(block)
    return "".join(out)


# The standard (barycentric) parameters of the regressor, per link in its own DH frame: the
# inertia tensor about the joints' common origin L = I_c + m (|c|^2 E - c c^T) (six entries)
# and the first moment m c. Every joint axis passes through one point, so the dynamics are
# linear in these 27 numbers alone (m itself never enters: no link translates).
STD_NAMES = [f"{name}{i}" for i in (1, 2, 3)
             for name in ("lxx", "lxy", "lxz", "lyy", "lyz", "lzz", "mx", "my", "mz")]
QDD = sp.symbols("qdd1 qdd2 qdd3", real=True)


def derive_regressor() -> list[list[sp.Expr]]:
    """Y(q, qd, qdd), 3 x 27: tau = B qdd + C qd + g = Y theta_std with the same kinematics,
    reduction and Christoffel symbols (Eq 2.15, Appendix A's sign) as :func:`derive`; gravity
    g0 stays a symbol (a known constant, not identified)."""
    r01, r02, r03 = rotations()
    z0 = sp.Matrix([0, 0, 1])
    z = [z0, r01 * z0, r02 * z0]
    rots = [r01, r02, r03]
    std = {name: sp.Symbol(name, real=True) for name in STD_NAMES}
    b = sp.zeros(3, 3)
    gvec = sp.Matrix([0, 0, P["g0"]])
    v = sp.Integer(0)
    for i in range(3):
        n = str(i + 1)
        big_l = sp.Matrix([[std["lxx" + n], std["lxy" + n], std["lxz" + n]],
                           [std["lxy" + n], std["lyy" + n], std["lyz" + n]],
                           [std["lxz" + n], std["lyz" + n], std["lzz" + n]]])
        jo = sp.zeros(3, 3)
        for j in range(i + 1):
            jo[:, j] = z[j]
        # rotation about the common origin: T_i = 1/2 w^T R L R^T w, w = Jo qd (Eq 2.6's two
        # terms, the translational one folded into L by the parallel-axis theorem)
        b += jo.T * rots[i] * big_l * rots[i].T * jo
        mc = rots[i] * sp.Matrix([std["mx" + n], std["my" + n], std["mz" + n]])
        v += -(gvec.T * mc)[0]
    bred = [[_reduce(b[i, j]) for j in range(3)] for i in range(3)]
    db = [[[_dq(bred[i][j], k) for k in range(3)] for j in range(3)] for i in range(3)]
    vred = _reduce(v)
    tau = []
    for i in range(3):
        t = sp.Integer(0)
        for j in range(3):
            t += bred[i][j] * QDD[j]
            for k in range(3):
                cijk = sp.Rational(1, 2) * (db[i][j][k] + db[i][k][j] - db[j][k][i])
                t += cijk * QD[j] * QD[k]
        t += _dq(vred, i)
        tau.append(sp.expand(t))
    syms = [std[name] for name in STD_NAMES]
    return [[_reduce(sp.expand(sp.diff(t, s))) for s in syms] for t in tau]


def generate_regressor() -> str:
    """The text of ``_regressor.py`` from a fresh derivation."""
    y = derive_regressor()
    flat = [e for row in y for e in row]
    reps, reduced = sp.cse(flat, symbols=sp.numbered_symbols("x"), optimizations="basic")
    lines = [
        '"""Generated by gimbal_rt.model.derive from the Lagrange derivation: do not edit.',
        "",
        "Regenerate with ``make derive``; tests check this file equals a fresh derivation.",
        "``regressor`` returns Y(q, qd, qdd) row-major (3 x 27) in the standard parameters of",
        "derive.STD_NAMES; it takes floats or numpy arrays (numpy's sin and cos).",
        '"""',
        "# ruff: noqa",
        "# mypy: ignore-errors",
        "from numpy import cos, sin",
        "",
        "STD_NAMES = (" + ", ".join(repr(n) for n in STD_NAMES) + ",)",
        "",
        "",
        "def regressor(q1, q2, q3, qd1, qd2, qd3, qdd1, qdd2, qdd3, g0):",
        "    s1 = sin(q1); c1 = cos(q1); s2 = sin(q2); c2 = cos(q2); s3 = sin(q3); c3 = cos(q3)",
    ]
    lines += [f"    {sym} = {sp.pycode(e, fully_qualified_modules=False)}" for sym, e in reps]
    outs = [sp.pycode(e, fully_qualified_modules=False) for e in reduced]
    lines.append("    return (")
    lines += [f"        {o}," for o in outs]
    lines.append("    )")
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    group = parser.add_mutually_exclusive_group(required=True)
    group.add_argument("--write", action="store_true",
                       help="regenerate _generated.py and _regressor.py")
    group.add_argument("--check", action="store_true",
                       help="exit 1 if _generated.py or _regressor.py is stale")
    args = parser.parse_args(argv)
    files = ((GENERATED, generate()), (REGRESSOR, generate_regressor()))
    if args.write:
        for path, text in files:
            path.write_text(text)
            print(f"wrote {path}")
        return 0
    stale = [path for path, text in files if not path.exists() or path.read_text() != text]
    for path in stale:
        print(f"{path} differs from a fresh derivation: run `make derive`", file=sys.stderr)
    if stale:
        return 1
    print("generated model code is up to date")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
