"""ε4P: flow-time admission of imperfect demonstrations for flow-matching policies.

The method as a library (numpy, torch, scikit-learn, pyarrow; no web, no
database): `e4p.data` reads datasets, `e4p.separability.diagnose_pm` finds
t_pm, `e4p.reliance.diagnose_tm` finds t_tm, `e4p.admission` holds the windows
and `e4p.train.train_policy` trains with them.
"""

__version__ = "0.1.0"
