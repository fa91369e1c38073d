"""The planning-based predictor: a learned cost over Frenet s, one parametrised cvxpy QP, IRL."""
