"""Solvers: least-squares terms and norm constraints, and the backends that hold them (admm, socp, bfgs)."""
