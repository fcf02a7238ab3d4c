"""Solvers behind the hybrid MPC: the exact enumeration on ProxSuite, and the MIQP peers (CPLEX)."""
