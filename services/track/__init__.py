"""`cofuse track`: the live fuser's tracking code run offline over a recording, with an accuracy
report against its ground truth and two per-epoch baselines."""
