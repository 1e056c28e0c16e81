"""Declaring the scenario parameters (vpc_ros.core.scenario.SCHEMA) on a node.

Every node declares the whole schema with ParameterDescriptors (type,
description with unit, read-only: a change needs a restart) so that the same
scenario YAML configures every node and `ros2 param describe` documents them.
Values are then validated by the core exactly as `vpc_run` does.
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


def descriptor(name, read_only=True):
    """ParameterDescriptor of a schema parameter."""
    p = SCHEMA[name]
    unit = f' [{p.unit}]' if p.unit else ''
    return ParameterDescriptor(name=name, type=_TYPES[p.kind][0], description=p.description + unit,
                               read_only=read_only)


def declare(node, names):
    """Declare ``names`` (schema parameters) on ``node``; returns {name: value}.

    An empty-list default (e.g. ``obstacles.circles``) is declared without a
    value, ROS cannot type an empty list; unset means empty.  Raises
    ConfigError with one line naming the parameter on a wrong type.
    """
    values = {}
    for name in names:
        p = SCHEMA[name]
        default = p.default if p.default != [] else _TYPES[p.kind][1]
        try:
            node.declare_parameter(name, default, descriptor(name))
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


def declare_scenario(node):
    """Declare every schema parameter and build the validated Scenario (ConfigError if bad).

    A parameter given to the node (params file or -p) that is not in the schema is an
    error, as in vpc_run: ROS would silently ignore a misspelt name.
    """
    given = getattr(node, '_parameter_overrides', {})   # what rcl parsed for this node
    unknown = sorted(set(given) - set(SCHEMA) - ROS_PARAMETERS)
    if unknown:
        raise ConfigError(f'unknown parameter {unknown[0]!r} (see the README for the list)')
    return build_scenario(declare(node, SCHEMA))
