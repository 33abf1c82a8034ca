"""A quarter car with a parallel inerter as an FMU (FMI 2.0 co-simulation), built by the
tests with pythonfmu: a model exported from "another tool" for the fmu: backend.

RK4 with four sub-steps per communication step, on a half-sine bump of 0.05 m over 0.09 s
starting at 0.5 s (doeflow's default road, moved earlier).
"""

import math

import numpy as np
from pythonfmu import Fmi2Causality, Fmi2Slave, Fmi2Variability, Real


class QuarterCarFmu(Fmi2Slave):
    author = "doeflow tests"
    description = "Quarter car with a parallel inerter on a half-sine bump"

    def __init__(self, **kwargs):
        super().__init__(**kwargs)
        self.ms, self.mu, self.c, self.b, self.kt = 63.0, 12.0, 1200.0, 20.0, 70000.0
        self.spring_k = 24000.0
        self.zs, self.tire = 0.0, 0.0
        self.state = np.zeros(4)
        for name in ("ms", "mu", "c", "b", "kt"):
            self.register_variable(Real(name, causality=Fmi2Causality.parameter,
                                        variability=Fmi2Variability.tunable))
        self.register_variable(Real("spring.k", causality=Fmi2Causality.parameter,
                                    variability=Fmi2Variability.tunable, getter=lambda: self.spring_k,
                                    setter=lambda v: setattr(self, "spring_k", v)))
        self.register_variable(Real("body.zs", causality=Fmi2Causality.output, getter=lambda: self.zs))
        self.register_variable(Real("tyre.deflection", causality=Fmi2Causality.output, getter=lambda: self.tire))
        # A local whose metric stem is body.zs's own (body_zs): listing both as outputs is an error.
        self.register_variable(Real("body_zs", causality=Fmi2Causality.local, getter=lambda: self.zs))

    @staticmethod
    def road(t):
        start, duration, height = 0.5, 0.09, 0.05
        return height * math.sin(math.pi * (t - start) / duration) if start <= t <= start + duration else 0.0

    def derivative(self, t, x):
        zs, vs, zu, vu = x
        M = np.array([[self.ms + self.b, -self.b], [-self.b, self.mu + self.b]])
        strut = self.spring_k * (zs - zu) + self.c * (vs - vu)
        force = np.array([-strut, strut - self.kt * (zu - self.road(t))])
        acc = np.linalg.solve(M, force)
        return np.array([vs, acc[0], vu, acc[1]])

    def do_step(self, current_time, step_size):
        h = step_size / 4
        x, t = self.state, current_time
        for _ in range(4):
            k1 = self.derivative(t, x)
            k2 = self.derivative(t + h / 2, x + h / 2 * k1)
            k3 = self.derivative(t + h / 2, x + h / 2 * k2)
            k4 = self.derivative(t + h, x + h * k3)
            x = x + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
            t += h
        self.state = x
        self.zs = float(x[0])
        self.tire = float(x[2] - self.road(t))
        return True
