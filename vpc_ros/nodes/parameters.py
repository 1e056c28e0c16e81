"""Declaring the scenario parameters (vpc_ros.core.scenario.SCHEMA) on a node.

Every node declares the whole schema with ParameterDescriptors (type,
description with unit, read-only unless the node applies changes live) so that
the same scenario YAML configures every node and `ros2 param describe` documents
them.  Values are then validated by the core exactly as `vpc_run` does; a node
with live parameters validates every change the same way (:func:`merged_params`).
"""

from rcl_interfaces.msg import ParameterDescriptor, ParameterType
from rclpy.exceptions import (InvalidParameterTypeException, InvalidParameterValueException,
                              ParameterUninitializedException)
from rclpy.parameter import Parameter

from vpc_ros.core.scenario import SCHEMA, ConfigError, build_scenario, check_type

_TYPES = {
    'double': (ParameterType.PARAMETER_DOUBLE, Parameter.Type.DOUBLE),
    'int': (ParameterType.PARAMETER_INTEGER, Parameter.Type.INTEGER),
    'bool': (ParameterType.PARAMETER_BOOL, Parameter.Type.BOOL),
    'string': (ParameterType.PARAMETER_STRING, Parameter.Type.STRING),
    'double[]': (ParameterType.PARAMETER_DOUBLE_ARRAY, Parameter.Type.DOUBLE_ARRAY),
    'int[]': (ParameterType.PARAMETER_INTEGER_ARRAY, Parameter.Type.INTEGER_ARRAY),
}


READ_ONLY = 'read-only: read once at start'


def descriptor(name, read_only=True, note=READ_ONLY):
    """ParameterDescriptor of a schema parameter; a read-only one says why (``note``)."""
    p = SCHEMA[name]
    unit = f' [{p.unit}]' if p.unit else ''
    why = f' ({note})' if read_only and note else ''
    return ParameterDescriptor(name=name, type=_TYPES[p.kind][0],
                               description=p.description + unit + why, read_only=read_only)


def parameter_value(parameter):
    """Python value of an rclpy Parameter as the schema expects it (arrays as lists, unset as [])."""
    value = parameter.value
    if value is None:
        return []
    if isinstance(value, (list, tuple)) or hasattr(value, 'tolist'):
        return list(value)
    return value


def declare(node, names, live=(), notes=None):
    """Declare ``names`` (schema parameters) on ``node``; returns {name: value}.

    Names in ``live`` are writable, the others read-only with the reason
    ``notes.get(name, READ_ONLY)``.  An empty-list default (e.g.
    ``obstacles.circles``) is declared without a value, ROS cannot type an
    empty list; unset means empty.  Raises ConfigError with one line naming the
    parameter on a wrong type.
    """
    values = {}
    notes = notes or {}
    for name in names:
        p = SCHEMA[name]
        default = p.default if p.default != [] else _TYPES[p.kind][1]
        desc = descriptor(name, name not in live, notes.get(name, READ_ONLY))
        try:
            node.declare_parameter(name, default, desc)
            values[name] = node.get_parameter(name).value
        except ParameterUninitializedException:
            values[name] = []
        except (InvalidParameterTypeException, InvalidParameterValueException) as exc:
            raise ConfigError(f'parameter {name} must be a {p.kind}: {exc}'.splitlines()[0]) from None
        if isinstance(values[name], (list, tuple)) or hasattr(values[name], 'tolist'):
            values[name] = list(values[name])
        values[name] = check_type(name, values[name])
    return values


ROS_PARAMETERS = {'use_sim_time', 'start_type_description_service'}


def declare_scenario(node, live=(), notes=None):
    """Declare every schema parameter and build the validated Scenario (ConfigError if bad).

    ``live`` and ``notes`` as in :func:`declare`.  A parameter given to the node
    (params file or -p) that is not in the schema is an error, as in vpc_run: ROS
    would silently ignore a misspelt name.
    """
    given = getattr(node, '_parameter_overrides', {})   # what rcl parsed for this node
    unknown = sorted(set(given) - set(SCHEMA) - ROS_PARAMETERS)
    if unknown:
        raise ConfigError(f'unknown parameter {unknown[0]!r} (see the README for the list)')
    return build_scenario(declare(node, SCHEMA, live, notes))


def merged_params(current, parameters):
    """``current`` {name: value} updated with rclpy Parameters of the schema, type-checked.

    Parameters outside the schema (use_sim_time ...) are ignored; ConfigError (one
    line naming the parameter) on a wrong type.  Validate the result with build_scenario.
    """
    merged = dict(current)
    for parameter in parameters:
        if parameter.name in SCHEMA:
            merged[parameter.name] = check_type(parameter.name, parameter_value(parameter))
    return merged
