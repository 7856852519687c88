"""Fitting model parameters to diagnostics (Rogowski current, B-dot arrival
times, the recovered armature's front wear): the measurement model, the
problem and its priors, the least-squares fit, its uncertainty (Laplace
from the SVD, profile-likelihood intervals, NUTS posterior), checks,
experiment design, figures, the diagnostics files and synthetic data.

The fit's parameter vector is `phi` ("fit-space coordinates",
`jaxrail.fitting.problem`); theta is the armature's rotation (M1)."""

from jaxrail.errors import FitError as FitError
from jaxrail.fitting.checks import profile as profile
from jaxrail.fitting.checks import resampled_refits as resampled_refits
from jaxrail.fitting.intervals import LEVELS as LEVELS
from jaxrail.fitting.intervals import fit_with_intervals as fit_with_intervals
from jaxrail.fitting.intervals import profile_intervals as profile_intervals
from jaxrail.fitting.least_squares import DEFAULT_SCAN as DEFAULT_SCAN
from jaxrail.fitting.least_squares import FitResult as FitResult
from jaxrail.fitting.least_squares import fit as fit
from jaxrail.fitting.least_squares import gauss_newton_stationary as gauss_newton_stationary
from jaxrail.fitting.least_squares import held_fit as held_fit
from jaxrail.fitting.least_squares import standard_error_summary as standard_error_summary
from jaxrail.fitting.measurement import WEAR_CORNERS as WEAR_CORNERS
from jaxrail.fitting.measurement import Measurements as Measurements
from jaxrail.fitting.measurement import Prediction as Prediction
from jaxrail.fitting.measurement import predict as predict
from jaxrail.fitting.plots import plot_fit as plot_fit
from jaxrail.fitting.problem import DEFAULT_KR_SIGMA as DEFAULT_KR_SIGMA
from jaxrail.fitting.problem import DEFAULT_PRIORS as DEFAULT_PRIORS
from jaxrail.fitting.problem import Problem as Problem
from jaxrail.fitting.problem import jacobian as jacobian
from jaxrail.fitting.problem import loss_jit as loss_jit
from jaxrail.fitting.problem import make_problem as make_problem
from jaxrail.fitting.problem import predict_jit as predict_jit
from jaxrail.fitting.problem import residuals as residuals
from jaxrail.fitting.problem import residuals_jit as residuals_jit
from jaxrail.fitting.problem import resolve_param as resolve_param
from jaxrail.fitting.problem import value_and_grad as value_and_grad
from jaxrail.fitting.uncertainty import svd_covariance as svd_covariance
from jaxrail.fitting.wear_file import WearData as WearData
from jaxrail.fitting.wear_file import load_wear as load_wear
