"""The delay-free transformation, eqs. (3)-(5) of the paper.

With B_bar = A^-h1 B and C_bar = C A^-h2 (h = h1 + h2),

    z(k)  = x(k) + sum_{j=k-h1}^{k-1} A^(k-1-j) B_bar u(j)               (3)
    y~(k) = y(k) + C_bar sum_{j=k-h}^{k-1} A^(k-1-j) B_bar u(j)           (4)

turn the delayed plant (1) into z(k+1) = A z(k) + B_bar u(k) + w(k), y~(k) = C_bar z(k) + noise
(5). Inputs before k = 0 are zero.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from testudo.model.scenario import Dynamics


class DelayFreeTransform:
    """B_bar, C_bar and the sums of (3) and (4) for one shared model."""

    def __init__(self, dynamics: Dynamics) -> None:
        A, B, C = dynamics.A, dynamics.B, dynamics.C
        self.h1, self.h2 = dynamics.h1, dynamics.h2
        self.h = self.h1 + self.h2
        A_inv = np.linalg.inv(A)
        self.B_bar = np.linalg.matrix_power(A_inv, self.h1) @ B
        self.C_bar = C @ np.linalg.matrix_power(A_inv, self.h2)
        # A^p B_bar for p = 0..h-1, the terms of both sums.
        self._AB = [np.linalg.matrix_power(A, p) @ self.B_bar for p in range(max(self.h, 1))]

    def input_sum(self, past_inputs: Sequence[np.ndarray], count: int) -> np.ndarray:
        """sum_{p=0}^{count-1} A^p B_bar u(k-1-p); `past_inputs[0]` is u(k-1)."""
        total = np.zeros(self.B_bar.shape[0])
        for p in range(min(count, len(past_inputs))):
            total = total + self._AB[p] @ past_inputs[p]
        return total

    def input_sums(self, past_inputs: Sequence[np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
        """(input_sum(past, h1), input_sum(past, h)) in one pass: the first is the second's
        partial sum after h1 terms, the very same additions (the sums of (3) and (4))."""
        total = np.zeros(self.B_bar.shape[0])
        first = total
        for p in range(min(self.h, len(past_inputs))):
            if p == self.h1:
                first = total
            total = total + self._AB[p] @ past_inputs[p]
        return (total if self.h1 >= min(self.h, len(past_inputs)) else first), total

    def z(self, x: np.ndarray, past_inputs: Sequence[np.ndarray]) -> np.ndarray:
        """Eq. (3): the delay-free state from the true state and the inputs u(k-1), u(k-2), ..."""
        return x + self.input_sum(past_inputs, self.h1)

    def y_tilde(self, y: np.ndarray, past_inputs: Sequence[np.ndarray]) -> np.ndarray:
        """Eq. (4): the delay-free output from the delayed measurement."""
        return y + self.C_bar @ self.input_sum(past_inputs, self.h)
