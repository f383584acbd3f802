"""The safe-distribution program (paper Sec. IV-C) and its solvers: the native staged solver and cvxpylayers."""
