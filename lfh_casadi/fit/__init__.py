"""The fit: the learning problem, the bilevel and DiffQP solvers, variants and reports."""
