"""Honest routes: route candidates from the map (`candidates.py`), an online
Bayesian belief over each agent's route (`belief.py`), its routes grouped into
the ways it may take (`ways.py`, from where the map's routes run together:
`together.py`), map matching of whole
tracks (`matching.py`), their evaluation on track files (`evaluate.py`) and
the belief's cost per frame (`bench.py`)."""

from replay.routes.belief import BeliefConfig, BeliefFrame, RouteBelief
from replay.routes.candidates import CandidateConfig, Pairs, RouteIndex
from replay.routes.matching import MatchConfig, TrackMatch, match_track, match_track_detail

__all__ = [
    "BeliefConfig",
    "BeliefFrame",
    "CandidateConfig",
    "MatchConfig",
    "Pairs",
    "RouteBelief",
    "RouteIndex",
    "TrackMatch",
    "match_track",
    "match_track_detail",
]
