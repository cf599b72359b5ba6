"""Problems the solver does not solve yet, found by the stress profile.

Each entry is an honest ``found=False`` (never a wrong answer), recorded as a
strict xfail so that a fix shows up as an unexpected pass and the entry moves
to the regular tests. None is known at present: the LP-like stall of issue 5
(``psd_problem(0, 16, 11, 0, False)``) is solved since the proximal loop
became the proximal method of multipliers, and is now
``test_semidefinite.test_linear_program_16x11_matches_highs``.
"""
