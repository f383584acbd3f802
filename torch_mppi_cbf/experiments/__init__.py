"""The experiment engine: scene generators, sweeps, executors, episode records, statistics and tables.

Experiment code only: the controllers never import this package.
"""

from .fields import FieldSpec as FieldSpec, cluttered_field as cluttered_field, export_fields as export_fields
