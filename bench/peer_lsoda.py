"""Peer measurement: SciPy's LSODA on the LuGre-ground benchmark (bench_lugre_ground_1s.json).

The same model as capsubot-sim's ideal drive: the IM follows the utorque accelerations, so
the shell is a 1-DOF block driven by -m a_m(t) with LuGre ground friction; LSODA integrates
between the profile breakpoints (it is restarted at each). The schedule (cycle starts, step
durations, accelerations) is read from a capsubot result of the same job, so both solve the
same problem. Run:

    cargo run --release -p capsubot-client -- simulate examples/bench_lugre_ground_1s.json -o /tmp/r.json
    python3 bench/peer_lsoda.py /tmp/r.json REFERENCE_X

where REFERENCE_X is the final shell position of the tight reference run printed by
`cargo bench -p capsubot-sim --bench work_precision bench_lugre`.
"""
import json
import math
import sys
import time

from scipy.integrate import solve_ivp

M, m, g = 0.396, 0.05, 9.81
N = (M + m) * g
fc, fs, vs = 0.1 * N, 0.15 * N, 1e-3
s0, s1, s2 = 1e5, 316.23, 0.4


def rhs(a_m):
    def f(t, y):
        _, v, z = y
        gv = fc + (fs - fc) * math.exp(-(v / vs) ** 2)
        zd = v - s0 * abs(v) * z / gv
        ff = s0 * z + s1 * zd + s2 * v
        return [v, (-m * a_m - ff) / M, zd]
    return f


SIGNS = {"utorque_forward": [1, -1, -1, 1], "utorque_backward": [-1, 1, 1, -1],
         "contrarium_forward": [-1, 1], "contrarium_backward": [1, -1]}


def pieces(result, t_end):
    """The exact schedule capsubot ran: per cycle, its step durations and accelerations."""
    out, t = [], 0.0
    for c in result["cycles"]:
        t = c["start"]
        for d, a, s in zip(c["step_durations"], c["accelerations"], SIGNS[c["profile"]]):
            te = min(t + d, t_end)
            if te > t:
                out.append((t, te, s * a))
            t = te
    if t < t_end:
        out.append((t, t_end, 0.0))
    return out


def run(result, rtol, atol):
    y = [0.0, 0.0, 0.0]
    for t0, t1, a in pieces(result, 1.0):
        s = solve_ivp(rhs(a), (t0, t1), y, method="LSODA", rtol=rtol, atol=atol)
        y = list(s.y[:, -1])
    return y[0]


def main():
    result = json.load(open(sys.argv[1]))
    x_ref = float(sys.argv[2])
    print(f"{'rtol':>8} {'atol':>8} {'error [m]':>12} {'time [ms]':>10}")
    for rtol, atol in [(1e-6, 1e-9), (1e-8, 1e-11), (1e-10, 1e-13), (1e-12, 1e-15)]:
        best, x = math.inf, 0.0
        for _ in range(3):
            t0 = time.perf_counter()
            x = run(result, rtol, atol)
            best = min(best, time.perf_counter() - t0)
        print(f"{rtol:8.0e} {atol:8.0e} {abs(x - x_ref):12.3e} {1e3 * best:10.1f}")


if __name__ == "__main__":
    main()
