"""Free-field plant, impulse responses, Dirichlet eigenfrequencies, optimal control."""

from .dirichlet import box_eigenfrequencies, sphere_eigenfrequencies, spherical_bessel_zeros
from .freefield import distances, impulse_responses, transfer_matrix
from .optimal import mean_attenuation_db, optimal_command, total_pressure

__all__ = ["box_eigenfrequencies", "distances", "impulse_responses", "mean_attenuation_db",
           "optimal_command", "sphere_eigenfrequencies", "spherical_bessel_zeros",
           "total_pressure", "transfer_matrix"]
