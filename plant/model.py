"""The pneumatic model of docs/model.md: flow function, reversible port flows, right-hand side.

The physics lives once, in small compiled scalar functions (numba), so that the same code serves
one stroke in the plant node and ten thousand strokes at once in the optimiser.  The public
functions (:func:`flow_function`, :func:`port_flow`, :func:`rhs`) take and return numpy arrays.

State layout (axis 0 of every state array):

====  =========  ==============================================
row   name       meaning
====  =========  ==============================================
0     p1         chamber 1 (cap side) pressure [Pa]
1     T1         chamber 1 temperature [K]
2     p2         chamber 2 (rod side) pressure [Pa]
3     T2         chamber 2 temperature [K]
4     x          piston position [m]
5     v          piston velocity [m/s]
6     m_sup_in   air taken from the supply so far [kg]
7     m_sup_out  air pushed back into the supply so far [kg]
8     m_vent     air vented to the atmosphere so far [kg]
9     m_atm_in   air drawn in from the atmosphere so far [kg]
====  =========  ==============================================

Rows 6-9 are accumulators: they let the integrator account for the air exactly as it integrates
the pressures, so that the mass balance can be checked.
"""
from __future__ import annotations

import math

import numpy as np
from numba import njit

from dbc.valves import PORT_BITS, PORT_VALVES

from .params import CylinderParams

__all__ = [
    "STATE_NAMES",
    "NSTATE",
    "NPHYS",
    "SIGMA_CRIT",
    "PHI_CHOKED",
    "flow_function",
    "port_flow",
    "rhs",
    "chamber_masses",
    "initial_state",
    "net_force",
]

from .layout import MAI, MSI, MSO, MVE, NPHYS, NSTATE, P1, P2, STATE_NAMES, T1, T2, V, X  # noqa: F401

#: The paper's constants for k = 1.4: critical pressure ratio and the choked flow-function value.
SIGMA_CRIT = 0.528
PHI_CHOKED = 0.579

# the parameter-vector layout (CylinderParams.to_vector): plant.layout
from .layout import (_A1, _A2, _ALPHA, _B1, _B2, _C1, _C2, _CATM, _CE1, _CE2, _CSUP, _CV, _CX, _F1, _F2,  # noqa: F401
                     _FC1, _FC2, _FE1, _FE2, _FX,
                     _FR0, _FRC, _FRIC, _FRS, _K, _KR, _L, _LC1, _LC2, _M, _P, _PA, _PIBORE, _PLAIN, _PM, _R,
                     _SM1, _SM2, _SQKR, _TA, _TM, _TOFF, _TON, _TOPEN, _TW, _VS, _VTYPE, _X01, _X02, _XC1, _XC2,
                     NQ)

#: the independent ports' valve bits in a state code (dbc.valves.PORT_BITS, as compile-time ints)
_S1, _E1, _S2, _E2, _XO = (PORT_BITS[v] for v in PORT_VALVES)

#: ISO 6358 reference conditions (ANR)
_RHO0 = 1.185
_T0 = 293.15
#: effective area per unit of sonic conductance (plant.params.iso6358_area, for k = 1.4,
#: R = 288): the cushion throttle scales an ISO 6358 line by the ratio of the areas
_AREA_PER_C = _RHO0 * math.sqrt(288.0 * _T0 / 1.4) / 0.579


@njit(cache=True, error_model="numpy")
def _phi(sigma, k):
    """Flow function φ(σ) of docs/model.md, 'Equations' (σ = p_down / p_up, 0 < σ <= 1)."""
    if sigma < SIGMA_CRIT:
        return PHI_CHOKED
    if sigma >= 1.0:
        return 0.0
    # σ^(2/k) - σ^((k+1)/k) = a (a - σ) with a = σ^(1/k): one power instead of two
    a = math.exp(math.log(sigma) / k)
    d = a * (a - sigma)
    if d <= 0.0:
        return 0.0
    return math.sqrt(2.0 / (k - 1.0) * d)


@njit(cache=True, error_model="numpy")
def _port(p, T, pr, Tr, cr, f, k, sqkr):
    """Signed mass flow into a chamber (p, T) from a reservoir (pr, Tr) through area f.

    ``cr`` is sqrt(k / (R Tr)) and ``sqkr`` sqrt(k / R), precomputed.  Returns (G, T_cross):
    G > 0 flows into the chamber; T_cross is the temperature of the air that crosses the port
    (the reservoir's when flowing in, the chamber's when flowing out).
    """
    if pr > p:
        return f * pr * cr * _phi(p / pr, k), Tr
    return -f * p * sqkr / math.sqrt(T) * _phi(pr / p, k), T


@njit(cache=True, error_model="numpy")
def _port_iso(p, T, pr, Tr, C, bcr, mexp):
    """ISO 6358 signed mass flow into a chamber (p, T) from a reservoir (pr, Tr) through a line
    of sonic conductance C [m³/(s·Pa)], critical pressure ratio bcr and subsonic index mexp:
    G = C·ρ0·p_up·sqrt(T0/T_up)·ψ, ψ = 1 choked (σ <= b), else (1 - ((σ - b)/(1 - b))²)^m."""
    if pr > p:
        up, Tu, sigma, sgn = pr, Tr, p / pr, 1.0
    else:
        up, Tu, sigma, sgn = p, T, pr / p, -1.0
    if sigma >= 1.0:
        return 0.0, Tr if sgn > 0 else T
    if sigma <= bcr:
        psi = 1.0
    else:
        r = (sigma - bcr) / (1.0 - bcr)
        w = 1.0 - r * r
        psi = math.sqrt(w) if mexp == 0.5 else w ** mexp
    return sgn * C * _RHO0 * up * math.sqrt(_T0 / Tu) * psi, (Tr if sgn > 0 else T)


@njit(cache=True, error_model="numpy")
def _line(p, T, pr, Tr, cr, i, q, x=0.0):
    """Signed flow through line i (1 or 2) into its chamber from a reservoir, by the line's law;
    air leaving a chamber whose piston is in its cushion (``x`` past the cushion's start) passes
    only the cushion throttle."""
    if i == 1:
        if q[_C1] > 0.0:
            g, tc = _port_iso(p, T, pr, Tr, q[_C1], q[_B1], q[_SM1])
        else:
            g, tc = _port(p, T, pr, Tr, cr, q[_F1], q[_K], q[_SQKR])
        if g < 0.0 and x < q[_XC1]:
            full = q[_F1] if q[_C1] <= 0.0 else q[_C1] * _AREA_PER_C
            if q[_FC1] < full:
                g *= q[_FC1] / full
        return g, tc
    if q[_C2] > 0.0:
        g, tc = _port_iso(p, T, pr, Tr, q[_C2], q[_B2], q[_SM2])
    else:
        g, tc = _port(p, T, pr, Tr, cr, q[_F2], q[_K], q[_SQKR])
    if g < 0.0 and x > q[_XC2]:
        full = q[_F2] if q[_C2] <= 0.0 else q[_C2] * _AREA_PER_C
        if q[_FC2] < full:
            g *= q[_FC2] / full
    return g, tc


@njit(cache=True, error_model="numpy")
def _connections(u, vtype):
    """The open fractions (chamber to supply, chamber 1 to exhaust, ...) at spool position u;
    see :func:`plant.valve.connections` (written out here: the model may not import it).  For the
    independent-port topology (type 4) u is a state code (dbc.valves.port_state): each valve
    open (1) or closed (0)."""
    if vtype == 4.0:
        c = int(u)
        return (1.0 if c & _S1 else 0.0), (1.0 if c & _E1 else 0.0), (1.0 if c & _S2 else 0.0), \
            (1.0 if c & _E2 else 0.0)
    if vtype < 2.0:
        return 1.0 - u, u, u, 1.0 - u
    if u <= 0.5:
        w = 1.0 - 2.0 * u
        if vtype == 2.0:
            return w, 0.0, 0.0, w
        return w, 1.0 - w, 0.0, 1.0
    w = 2.0 * u - 1.0
    if vtype == 2.0:
        return 0.0, w, w, 0.0
    return 0.0, 1.0, w, 1.0 - w


@njit(cache=True, error_model="numpy")
def resting(Y, rate, q):
    """The valve input Y (changing at ``rate``) rests in a state whose chambers each see one
    reservoir through their own line, or none (closed): a directional valve in one of its end
    positions, the independent ports in any state without the cross-over open (whose chambers
    feed each other).  Where the adaptive kernel holds a chamber at its reservoir after the
    arrival, and ends a hold pinned (plant._adaptive.hold_chambers, pinned)."""
    if rate != 0.0:
        return False
    if q[_VTYPE] == 4.0:
        return Y == int(Y) and (int(Y) & _XO) == 0
    return Y == 0.0 or Y == 1.0


@njit(cache=True, error_model="numpy")
def line_to_atm(Y, q, i):
    """Chamber i's (1 or 2) line is open to the atmosphere in the resting valve state Y
    (:func:`resting`): a directional valve's chamber 1 with the valve energised, chamber 2 with
    it at rest; a port's chamber with its exhaust valve open."""
    if q[_VTYPE] == 4.0:
        return (int(Y) & (_E1 if i == 1 else _E2)) != 0
    return (Y > 0.5) == (i == 1)


@njit(cache=True, error_model="numpy")
def reservoirs(Y, q):
    """The pressures of the reservoirs the valve in state Y connects chambers 1 and 2 to, where
    a port's flow can reverse (the drivers locate that): a directional valve's by its side of the
    centre; for the independent ports a chamber open to the supply or to the exhaust alone, nan
    for a closed one (no reversal to locate)."""
    if q[_VTYPE] == 4.0:
        c = int(Y)
        pr1 = q[_PM] if c & _S1 else q[_PA] if c & _E1 else np.nan
        pr2 = q[_PM] if c & _S2 else q[_PA] if c & _E2 else np.nan
        return pr1, pr2
    if Y > 0.5:
        return q[_PA], q[_PM]
    return q[_PM], q[_PA]


@njit(cache=True, error_model="numpy")
def _split(p, T, fs, fe, i, q, x):
    """Flow into chamber i through the fraction fs of its line open to the supply and fe open to
    the exhaust: (G, crossing temperature, from the supply, from the atmosphere)."""
    gs = 0.0
    ts = T
    if fs > 0.0:
        gs, ts = _line(p, T, q[_PM], q[_TM], q[_CSUP], i, q, x)
        gs *= fs
    ge = 0.0
    te = T
    if fe > 0.0:
        ge, te = _line(p, T, q[_PA], q[_TA], q[_CATM], i, q, x)
        ge *= fe
    g = gs + ge
    # the energy the two streams carry, as one stream at its mean crossing temperature
    tc = (gs * ts + ge * te) / g if g != 0.0 else T
    return g, tc, gs, ge


@njit(cache=True, error_model="numpy")
def _valve_flow(p, T, pr, Tr, cr, f, C, bcr, mexp, i, q, x):
    """Signed flow into chamber i (p, T) from a reservoir (pr, Tr) through one 2/2 valve of the
    independent-port topology: ISO 6358 (conductance C, with b, m) where C > 0, else the paper's
    orifice of area f; air leaving a chamber in its cushion passes only the cushion throttle."""
    if C > 0.0:
        g, tc = _port_iso(p, T, pr, Tr, C, bcr, mexp)
        full = C * _AREA_PER_C
    else:
        g, tc = _port(p, T, pr, Tr, cr, f, q[_K], q[_SQKR])
        full = f
    if g < 0.0 and i > 0:       # (i = 0: the cross-over, inside the cylinder's ports)
        fc = q[_FC1] if i == 1 else q[_FC2]
        cushioned = x < q[_XC1] if i == 1 else x > q[_XC2]
        if cushioned and fc < full:
            g *= fc / full
    return g, tc


@njit(cache=True, error_model="numpy")
def _port_flows(p1, t1, p2, t2, x, code, q):
    """The independent-port topology in state ``code``: (G1, T*1, G2, T*2, from the supply, from
    the atmosphere).  Each chamber's supply valve is its line (f_i or C_i); its exhaust valve
    fe_i or Ce_i (0: the line's); the cross-over fx or Cx moves air between the chambers and
    counts to neither reservoir.  A chamber with several streams takes their energy as one
    stream at the mean crossing temperature (as :func:`_split`)."""
    c = int(code)
    iso = q[_C1] > 0.0 or q[_C2] > 0.0
    g1 = e1 = g2 = e2 = sup = atm = 0.0
    for i in (1, 2):
        p, T = (p1, t1) if i == 1 else (p2, t2)
        f = q[_F1] if i == 1 else q[_F2]
        C = q[_C1] if i == 1 else q[_C2]
        bcr = q[_B1] if i == 1 else q[_B2]
        mexp = q[_SM1] if i == 1 else q[_SM2]
        g = 0.0
        e = 0.0
        if c & (_S1 if i == 1 else _S2):
            gs, ts = _valve_flow(p, T, q[_PM], q[_TM], q[_CSUP], f, C, bcr, mexp, i, q, x)
            g += gs
            e += gs * ts
            sup += gs
        if c & (_E1 if i == 1 else _E2):
            fe = q[_FE1] if i == 1 else q[_FE2]
            ce = q[_CE1] if i == 1 else q[_CE2]
            ge, te = _valve_flow(p, T, q[_PA], q[_TA], q[_CATM], fe if fe > 0.0 else f,
                                 (ce if ce > 0.0 else C) if iso else 0.0, bcr, mexp, i, q, x)
            g += ge
            e += ge * te
            atm += ge
        if i == 1:
            g1, e1 = g, e
        else:
            g2, e2 = g, e
    if c & _XO and (q[_FX] > 0.0 or q[_CX] > 0.0):
        # chamber 2 is chamber 1's reservoir through the cross-over (either way)
        gx, tx = _valve_flow(p1, t1, p2, t2, math.sqrt(q[_K] / (q[_R] * t2)), q[_FX], q[_CX], q[_B1], q[_SM1],
                             0, q, x)
        g1 += gx
        e1 += gx * tx
        g2 -= gx
        e2 -= gx * tx
    ts1 = e1 / g1 if g1 != 0.0 else t1
    ts2 = e2 / g2 if g2 != 0.0 else t2
    return g1, ts1, g2, ts2, sup, atm


@njit(cache=True, error_model="numpy", inline="never")
def _flows(p1, t1, p2, t2, x, Y, q):
    """Both lines' flows for anything but the paper's orifices and valve position:
    (G1, T*1, G2, T*2, from the supply, from the atmosphere)."""
    if q[_VTYPE] == 4.0:
        return _port_flows(p1, t1, p2, t2, x, Y, q)
    if q[_VTYPE] == 0.0 and (Y == 0.0 or Y == 1.0):
        # the 4/2 in one of its positions, through ISO 6358 lines or cushions
        if Y > 0.5:  # energised: chamber 1 -> atmosphere, chamber 2 -> supply
            g1, ts1 = _line(p1, t1, q[_PA], q[_TA], q[_CATM], 1, q, x)
            g2, ts2 = _line(p2, t2, q[_PM], q[_TM], q[_CSUP], 2, q, x)
            return g1, ts1, g2, ts2, g2, g1
        g1, ts1 = _line(p1, t1, q[_PM], q[_TM], q[_CSUP], 1, q, x)
        g2, ts2 = _line(p2, t2, q[_PA], q[_TA], q[_CATM], 2, q, x)
        return g1, ts1, g2, ts2, g1, g2
    # any valve at any spool position: each line's area split between supply and exhaust
    s1, e1, s2, e2 = _connections(Y, q[_VTYPE])
    g1, ts1, sup1, atm1 = _split(p1, t1, s1, e1, 1, q, x)
    g2, ts2, sup2, atm2 = _split(p2, t2, s2, e2, 2, q, x)
    return g1, ts1, g2, ts2, sup1 + sup2, atm1 + atm2


@njit(cache=True, error_model="numpy", inline="never")
def _wall_heat(t1, t2, x, q):
    """Heat flowing from the walls into chambers 1 and 2 [W]: faces and barrel of each."""
    h1 = q[_ALPHA] * (2.0 * q[_A1] + q[_PIBORE] * (q[_X01] + x)) * (q[_TW] - t1)
    h2 = q[_ALPHA] * (2.0 * q[_A2] + q[_PIBORE] * (q[_L] + q[_X02] - x)) * (q[_TW] - t2)
    return h1, h2


@njit(cache=True, error_model="numpy", inline="never")
def friction_force(v, p1, p2, fpn, q):
    """Seal friction [N] opposing the motion (v != 0), or at rest the part of the pneumatic force
    ``fpn`` that stiction holds (|fpn| up to the breakaway level)."""
    fcoul = q[_FR0] + q[_FRC] * (p1 + p2)
    fstat = q[_FRS] * fcoul
    if v == 0.0:
        if abs(fpn) <= fstat:
            return fpn
        return fstat if fpn > 0.0 else -fstat
    u = v / q[_VS]
    f = fcoul + (fstat - fcoul) * math.exp(-u * u)
    return (f if v > 0.0 else -f) + q[_CV] * v


@njit(cache=True, error_model="numpy")
def derivs(y, Y, q, out, off):
    """Right-hand side of the 10-row state for valve signal Y (0 or 1) and parameters q,
    written to ``out[off:off + 10]`` (an offset rather than a view: no array object per call).

    The piston rests against a stop (x at or beyond it, not moving away, force pushing into it);
    it never moves behind its stops.  The paper's model alone is :func:`derivs_paper`.
    """
    if paper_applies(Y, q):
        derivs_paper(y, Y, q, out, off)
        return
    k = q[_K]
    R = q[_R]
    p1 = y[P1]
    t1 = y[T1]
    p2 = y[P2]
    t2 = y[T2]
    x = y[X]
    v = y[V]
    # ISO 6358 lines, cushions, any valve at any spool position (the paper's model: derivs_paper)
    g1, ts1, g2, ts2, sup, atm = _flows(p1, t1, p2, t2, x, Y, q)
    v1 = q[_A1] * (q[_X01] + x)
    v2 = q[_A2] * (q[_L] + q[_X02] - x)
    dv1 = q[_A1] * v
    dv2 = -q[_A2] * v
    kr = q[_KR]
    dp1 = (kr * g1 * ts1 - k * p1 * dv1) / v1
    dp2 = (kr * g2 * ts2 - k * p2 * dv2) / v2
    if q[_ALPHA] > 0.0:
        h1, h2 = _wall_heat(t1, t2, x, q)
        dp1 += (k - 1.0) * h1 / v1
        dp2 += (k - 1.0) * h2 / v2
    out[off + P1] = dp1
    out[off + P2] = dp2
    out[off + T1] = t1 * (dp1 / p1 + dv1 / v1 - R * t1 * g1 / (p1 * v1))
    out[off + T2] = t2 * (dp2 / p2 + dv2 / v2 - R * t2 * g2 / (p2 * v2))
    a = (p1 * q[_A1] - p2 * q[_A2] - q[_P]) / q[_M]
    if q[_FRIC] > 0.0:
        fpn = p1 * q[_A1] - p2 * q[_A2] - q[_P]
        a = (fpn - friction_force(v, p1, p2, fpn, q)) / q[_M]
    x_lo = q[_X01]
    x_hi = q[_L] - q[_X01]
    if x <= x_lo and v >= 0.0 and a < 0.0:
        a = 0.0
    elif x >= x_hi and v <= 0.0 and a > 0.0:
        a = 0.0
    out[off + X] = v
    out[off + V] = a
    out[off + MSI] = sup if sup > 0.0 else 0.0
    out[off + MSO] = -sup if sup < 0.0 else 0.0
    out[off + MVE] = -atm if atm < 0.0 else 0.0
    out[off + MAI] = atm if atm > 0.0 else 0.0


@njit(cache=True, error_model="numpy")
def paper_applies(Y, q) -> bool:
    """The paper's model is the whole model here: its lines, its valve in one of its two
    positions, no friction, no heat, no cushions (:func:`derivs_paper` may stand in for
    :func:`derivs`)."""
    return q[_PLAIN] > 0.0 and (Y == 0.0 or Y == 1.0)


@njit(cache=True, error_model="numpy")
def derivs_paper(y, Y, q, out, off):
    """:func:`derivs` for the paper's model alone (where :func:`paper_applies`), written out as
    it always was: a small leaf function, so that the integrator's stage loop keeps its speed
    (the untaken branches of the full right-hand side cost it a third)."""
    k = q[_K]
    R = q[_R]
    p1 = y[P1]
    t1 = y[T1]
    p2 = y[P2]
    t2 = y[T2]
    x = y[X]
    v = y[V]
    sqkr = q[_SQKR]
    if Y > 0.5:  # energised: chamber 1 -> atmosphere, chamber 2 -> supply
        g1, ts1 = _port(p1, t1, q[_PA], q[_TA], q[_CATM], q[_F1], k, sqkr)
        g2, ts2 = _port(p2, t2, q[_PM], q[_TM], q[_CSUP], q[_F2], k, sqkr)
        sup, atm = g2, g1
    else:  # spring position: chamber 1 -> supply, chamber 2 -> atmosphere
        g1, ts1 = _port(p1, t1, q[_PM], q[_TM], q[_CSUP], q[_F1], k, sqkr)
        g2, ts2 = _port(p2, t2, q[_PA], q[_TA], q[_CATM], q[_F2], k, sqkr)
        sup, atm = g1, g2
    v1 = q[_A1] * (q[_X01] + x)
    v2 = q[_A2] * (q[_L] + q[_X02] - x)
    dv1 = q[_A1] * v
    dv2 = -q[_A2] * v
    kr = q[_KR]
    dp1 = (kr * g1 * ts1 - k * p1 * dv1) / v1
    dp2 = (kr * g2 * ts2 - k * p2 * dv2) / v2
    out[off + P1] = dp1
    out[off + P2] = dp2
    out[off + T1] = t1 * (dp1 / p1 + dv1 / v1 - R * t1 * g1 / (p1 * v1))
    out[off + T2] = t2 * (dp2 / p2 + dv2 / v2 - R * t2 * g2 / (p2 * v2))
    a = (p1 * q[_A1] - p2 * q[_A2] - q[_P]) / q[_M]
    x_lo = q[_X01]
    x_hi = q[_L] - q[_X01]
    if x <= x_lo and v >= 0.0 and a < 0.0:
        a = 0.0
    elif x >= x_hi and v <= 0.0 and a > 0.0:
        a = 0.0
    out[off + X] = v
    out[off + V] = a
    out[off + MSI] = sup if sup > 0.0 else 0.0
    out[off + MSO] = -sup if sup < 0.0 else 0.0
    out[off + MVE] = -atm if atm < 0.0 else 0.0
    out[off + MAI] = atm if atm > 0.0 else 0.0


@njit(cache=True, error_model="numpy")
def _rhs_batch(y, Y, q, out):
    n = y.shape[1]
    yi = np.empty(NSTATE)
    oi = np.empty(NSTATE)
    for j in range(n):
        for i in range(NSTATE):
            yi[i] = y[i, j]
        derivs(yi, Y[j], q[j], oi, 0)
        for i in range(NSTATE):
            out[i, j] = oi[i]


def _param_rows(params, n: int) -> np.ndarray:
    if isinstance(params, CylinderParams):
        return np.broadcast_to(params.to_vector(), (n, NQ)).copy()
    rows = np.asarray(params, dtype=np.float64)
    if rows.ndim == 1:
        rows = rows[None, :]
    if rows.shape[-1] != NQ:
        raise ValueError(f"parameter rows must have {NQ} entries (CylinderParams.to_vector()), got {rows.shape[-1]}")
    return np.ascontiguousarray(np.broadcast_to(rows, (n, NQ)))


def rhs(y, Y, params: CylinderParams | np.ndarray = CylinderParams()):
    """Time derivative of the state for valve signal Y, over numpy arrays.

    ``y`` has 6 or 10 rows on axis 0 (see the module docstring) and any number of columns (one
    per cylinder); ``Y`` broadcasts against the columns; ``params`` is one
    :class:`CylinderParams` or a (N, NQ) array of :meth:`CylinderParams.to_vector` rows.  Returns an array shaped
    like ``y``.  With 6 rows only the physical derivatives are returned.
    """
    y = np.asarray(y, dtype=np.float64)
    rows = y.shape[0]
    if rows not in (NPHYS, NSTATE):
        raise ValueError(f"state must have {NPHYS} or {NSTATE} rows on axis 0, got {rows}")
    shape = y.shape[1:]
    flat = y.reshape(rows, -1)
    n = flat.shape[1]
    full = np.zeros((NSTATE, n))
    full[:rows] = flat
    Yv = np.ascontiguousarray(np.broadcast_to(np.asarray(Y, dtype=np.float64).reshape(-1) if np.ndim(Y) else np.float64(Y), (n,)))
    out = np.empty((NSTATE, n))
    _rhs_batch(full, Yv, _param_rows(params, n), out)
    return out[:rows].reshape((rows,) + shape)


def flow_function(sigma, k: float = 1.4):
    """φ(σ) of docs/model.md over an array of pressure ratios 0 < σ <= 1."""
    sigma = np.asarray(sigma, dtype=np.float64)
    if np.any(~(sigma > 0)) or np.any(sigma > 1):
        raise ValueError("pressure ratio sigma must lie in (0, 1]")
    return np.vectorize(lambda s: _phi(s, k), otypes=[float])(sigma)


def port_flow(p, T, p_res, T_res, f, k: float = 1.4, R: float = 288.0):
    """Signed mass flow [kg/s] into a chamber (p [Pa], T [K]) from a reservoir (p_res, T_res)
    through effective area f [m²], with the temperature of the crossing air [K]."""
    fun = np.vectorize(lambda a, b, c, d, e: _port(a, b, c, d, math.sqrt(k / (R * d)), e, k, math.sqrt(k / R)),
                       otypes=[float, float])
    return fun(p, T, p_res, T_res, f)


def chamber_masses(y, params: CylinderParams):
    """Air masses [kg] in chambers 1 and 2 from the ideal gas law m = p V / (R T)."""
    y = np.asarray(y, dtype=np.float64)
    v1 = params.F1 * (params.x01 + y[X])
    v2 = params.F2 * (params.L + params.x02 - y[X])
    return y[P1] * v1 / (params.R * y[T1]), y[P2] * v2 / (params.R * y[T2])


def net_force(y, params: CylinderParams):
    """Net force on the piston [N] (positive extends)."""
    y = np.asarray(y, dtype=np.float64)
    return y[P1] * params.F1 - y[P2] * params.F2 - params.P


def initial_state(params: CylinderParams, direction: str = "extend") -> np.ndarray:
    """The rest state before a stroke (docs/model.md): at the start stop, the driving chamber at
    atmosphere and the other at supply pressure, both at Ta.  Retract mirrors it at x_end."""
    y = np.zeros(NSTATE)
    y[T1] = y[T2] = params.Ta
    if direction == "extend":
        y[P1], y[P2], y[X] = params.pa, params.pm, params.x_start
    elif direction == "retract":
        y[P1], y[P2], y[X] = params.pm, params.pa, params.x_end
    else:
        raise ValueError(f"direction must be 'extend' or 'retract', got {direction!r}")
    return y
