"""The message types the bank measures with: one declaration per type.

A :class:`MessageType` declares, in serialised order, the fields after the header that the estimator
reads (:class:`Field`: a vector, a quaternion, a covariance block, a double, an integer), which
vectors can be measured and where their covariance is, and which frame each vector is in (the frame
rule: ``header.frame_id``, or ``child_frame_id`` for an Odometry's twist, REP 105).  Everything else
is derived from it:

- the compiled CDR decoder's value table (:attr:`MessageType.layout`, :mod:`mm_estimator.io.cdr`):
  the strings after the stamp, the doubles in serialised order, the integers before and after them;
- the readers' columns (:meth:`MessageType.value_index`) and covariance blocks
  (:meth:`MessageType.covariance_for`), the field check (:meth:`MessageType.check_field`) and the frame
  a measurement is checked against (:meth:`MessageType.frame_of`), :mod:`mm_estimator.io.messages`;
- the parameter schema's choices of ``measurement.<name>.type`` (:data:`MESSAGE_TYPES`) and
  ``orientation_source.<name>.type`` (:data:`ORIENTATION_TYPES`), and the README's table of message
  types (:mod:`mm_estimator.config.docs`).

A new type is one :func:`register_message_type` call.  A name that is not registered is an error
(:func:`message_type`), never a default.
"""

from __future__ import annotations

from collections.abc import Callable, Collection, Iterator
from dataclasses import dataclass
from functools import cached_property

HEADER, CHILD = 'header.frame_id', 'child_frame_id'
"""Where a vector's frame is: the header's frame_id, or the message's child_frame_id (REP 105)."""

ANGLES = ('roll', 'pitch', 'yaw')
"""The components a quaternion is measured by (intrinsic Z-Y-X Euler angles, as tf2's getRPY)."""

VECTOR, QUATERNION, COVARIANCE, DOUBLE, INTEGER = (
    'vector',
    'quaternion',
    'covariance',
    'double',
    'integer',
)
FIELD_KINDS = (VECTOR, QUATERNION, COVARIANCE, DOUBLE, INTEGER)


@dataclass(frozen=True)
class Reader:
    """How a type's values become (z, R) (:func:`mm_estimator.io.messages.make_reader`), and what of a
    measurement's configuration only this reader takes."""

    name: str
    parameters: tuple[str, ...] = ()
    """The ``measurement.<name>.`` parameters only this reader reads (another type's stream giving one
    is a start-up error)."""
    world_frame: bool = False
    """Its values are in the world frame already (``rotate_by`` is an error)."""
    lever_arm: bool = False
    """Its ``lever_arm`` offsets the measured position by the antenna's (derived quantities of the
    models with a heading state)."""


READERS: dict[str, Reader] = {
    r.name: r
    for r in (
        Reader('fields'),
        Reader('navsat', ('datum', 'lever_arm', 'yaw_offset'), world_frame=True, lever_arm=True),
    )
}
"""The readers by name: ``fields`` picks the configured fields' columns; ``navsat`` converts a geodetic
fix to the local frame."""

READER_PARAMETERS = tuple(dict.fromkeys(k for rd in READERS.values() for k in rd.parameters))
"""Every reader's own parameters (each a start-up error on a stream whose reader does not take it)."""


@dataclass(frozen=True)
class Field:
    """One field of a message type's serialised layout (after the header's strings)."""

    path: str
    """The attribute path (``pose.pose.position``, ``orientation_covariance``, ``status.status``)."""
    kind: str
    """One of :data:`FIELD_KINDS`."""
    covariance: str | None = None
    """A vector or quaternion: the path of its covariance block (None: the message has none)."""
    row: int = 0
    """... and its first row in that block (a pose's orientation: 3)."""
    frame: str = HEADER
    """A vector or quaternion: the frame it is in (:data:`HEADER` or :data:`CHILD`)."""
    size: int = 0
    """A covariance: its dimension n (n × n doubles, row-major); an integer: its bytes, negative for a
    signed one (int8: −1, uint16: 2)."""

    @property
    def doubles(self) -> int:
        """How many columns of the decoded values it takes."""
        return {VECTOR: 3, QUATERNION: 4, COVARIANCE: self.size * self.size}.get(self.kind, 1)

    @property
    def components(self) -> tuple[str, ...]:
        """The components a measurement names (``point.x``, ``orientation.yaw``)."""
        return {VECTOR: ('x', 'y', 'z'), QUATERNION: ANGLES}.get(self.kind, ())


def vector(path: str, covariance: str | None = None, row: int = 0, frame: str = HEADER) -> Field:
    """A geometry_msgs Vector3 or Point (x, y, z doubles), measurable by component."""
    return Field(path, VECTOR, covariance, row, frame)


def quaternion(
    path: str, covariance: str | None = None, row: int = 0, frame: str = HEADER
) -> Field:
    """A geometry_msgs Quaternion (x, y, z, w), measurable as roll, pitch, yaw."""
    return Field(path, QUATERNION, covariance, row, frame)


def covariance(path: str, n: int) -> Field:
    """An n × n row-major covariance (float64[n*n])."""
    return Field(path, COVARIANCE, size=n)


def double(path: str) -> Field:
    """One float64."""
    return Field(path, DOUBLE)


def integer(path: str, size: int) -> Field:
    """An integer of ``size`` bytes (negative: signed), decoded as a double."""
    return Field(path, INTEGER, size=size)


@dataclass(frozen=True)
class Layout:
    """What the compiled decoder needs of a type (:func:`mm_estimator.io.cdr.decode_into`)."""

    strings: int
    """Strings after the stamp (frame_id; and child_frame_id)."""
    values: tuple[tuple[str, int], ...]
    """(field path, number of columns) in serialised order: the columns of the decoded values."""
    lead: tuple[int, ...]
    """The integers before the doubles (their sizes), the first columns."""
    trail: tuple[int, ...]
    """The integers after the doubles, the last columns."""


@dataclass(frozen=True)
class MessageType:
    """One message type: its serialised fields, what can be measured of it, and where its frames are."""

    name: str
    fields: tuple[Field, ...]
    """Every field after the header (and child_frame_id), in serialised order: the decoder reads them
    one after the other (aligned), so none may be left out.  It reads a header (stamp, frame_id),
    optionally one more string, then integers, doubles, integers: a layout of another shape is refused
    at registration.  ``test/test_cdr.py`` checks every registered type against rosbags' own
    deserialisation."""
    child_frame_id: bool = False
    """A string ``child_frame_id`` right after the header (nav_msgs/msg/Odometry)."""
    orientation: str | None = None
    """The quaternion an orientation source of this type reads (None: not an orientation source)."""
    reader: str = 'fields'
    """One of :data:`READERS`."""
    computed: tuple[Field, ...] = ()
    """Measurable vectors the reader computes rather than reads (NavSatFix's local ``position``)."""
    doc: str = ''
    """One line for the README's table of message types."""

    @cached_property
    def layout(self) -> Layout:
        kinds = [f.kind == INTEGER for f in self.fields]
        lead = 0
        while lead < len(kinds) and kinds[lead]:
            lead += 1
        trail = 0
        while trail < len(kinds) - lead and kinds[len(kinds) - 1 - trail]:
            trail += 1
        if any(kinds[lead : len(kinds) - trail]):
            raise ValueError(
                f'message type {self.name}: the decoder reads integers only before and after the '
                f'doubles; fields {[f.path for f in self.fields]}'
            )
        return Layout(
            2 if self.child_frame_id else 1,
            tuple((f.path, f.doubles) for f in self.fields),
            tuple(f.size for f in self.fields[:lead]),
            tuple(f.size for f in self.fields[len(self.fields) - trail :]),
        )

    @cached_property
    def vectors(self) -> dict[str, Field]:
        """Measurable vector path -> its declaration (vectors and quaternions, and the computed ones)."""
        return {f.path: f for f in self.fields + self.computed if f.components}

    @cached_property
    def cov_dim(self) -> dict[str, int]:
        """Covariance path -> its dimension n."""
        return {f.path: f.size for f in self.fields if f.kind == COVARIANCE}

    def value_count(self) -> int:
        return sum(c for _, c in self.layout.values)

    def value_index(self) -> dict[str, int]:
        """Attribute path -> column of the decoded values: vectors and quaternions by component
        (``point.x``, ``pose.pose.orientation.w``) and by their first column, the others by path."""
        out: dict[str, int] = {}
        col = 0
        for f in self.fields:
            out[f.path] = col
            if f.kind in (VECTOR, QUATERNION):
                for k, c in enumerate('xyzw'[: f.doubles]):
                    out[f'{f.path}.{c}'] = col + k
            col += f.doubles
        return out

    def check_field(self, name: str) -> None:
        """ValueError unless ``name`` (``vector.component``) is a measurable field of this type."""
        vector_path, _, comp = name.rpartition('.')
        f = self.vectors.get(vector_path)
        if f is None:
            allowed = [f'{v}.{c}' for v, d in self.vectors.items() for c in d.components]
            raise ValueError(f'{name!r} is not a field of {self.name}; allowed: {allowed}')
        if comp not in f.components:
            raise ValueError(
                f'{name!r}: {vector_path} of {self.name} has components {list(f.components)}'
            )

    def covariance_for(self, name: str) -> tuple[str, int, int] | None:
        """(covariance path, row index, covariance dimension) of a measured field, or None."""
        vector_path, comp = name.rsplit('.', 1)
        f = self.vectors[vector_path]
        if f.covariance is None:
            return None
        return f.covariance, f.row + f.components.index(comp), self.cov_dim[f.covariance]

    def frame_of(self, fields: Collection[str]) -> str:
        """The frame that ``measurement.<name>.frame_id`` is checked against for these fields:
        :data:`CHILD` when every field's vector is declared in it, else :data:`HEADER`."""
        frames = {self.vectors[f.rsplit('.', 1)[0]].frame for f in fields}
        return CHILD if frames == {CHILD} else HEADER

    def check(self) -> None:
        """ValueError when the declaration is inconsistent (called by :func:`register_message_type`)."""
        if self.reader not in READERS:
            raise ValueError(
                f'message type {self.name}: reader {self.reader!r} is unknown; one of {tuple(READERS)}'
            )
        for f in self.fields + self.computed:
            if f.kind not in FIELD_KINDS:
                raise ValueError(
                    f'message type {self.name}: field {f.path} has kind {f.kind!r}; one of '
                    f'{FIELD_KINDS}'
                )
            if f.frame not in (HEADER, CHILD) or (f.frame == CHILD and not self.child_frame_id):
                raise ValueError(f'message type {self.name}: field {f.path} frame {f.frame!r}')
            if f.covariance is not None:
                n = self.cov_dim.get(f.covariance)
                if n is None or f.row + len(f.components) > n:
                    raise ValueError(
                        f'message type {self.name}: field {f.path} has covariance '
                        f'{f.covariance!r} row {f.row}, not a block of {n} rows of the type'
                    )
        if self.orientation is not None and (
            self.orientation not in self.vectors
            or self.vectors[self.orientation].kind != QUATERNION
        ):
            raise ValueError(
                f'message type {self.name}: orientation {self.orientation!r} is not a quaternion'
            )
        self.layout  # noqa: B018 (the decoder's shape is checked by building it)


MESSAGE_TYPES: dict[str, MessageType] = {}
"""Every registered message type by name, in registration order."""


def register_message_type(mt: MessageType) -> MessageType:
    """Add a message type (checked); ValueError when it is inconsistent or its name is taken."""
    if mt.name in MESSAGE_TYPES:
        raise ValueError(f'message type {mt.name} is registered twice')
    mt.check()
    MESSAGE_TYPES[mt.name] = mt
    return mt


def message_type(name: str) -> MessageType:
    """The declaration of a registered type; ValueError naming the registered ones otherwise."""
    mt = MESSAGE_TYPES.get(name)
    if mt is None:
        raise ValueError(f'message type {name!r} is not supported; one of {list(MESSAGE_TYPES)}')
    return mt


def reader_of(name: str) -> Reader:
    """The reader of a registered type (an unknown type: :data:`READERS`' ``fields``, whose stream is
    refused elsewhere by its type)."""
    mt = MESSAGE_TYPES.get(name)
    return READERS[mt.reader if mt is not None else 'fields']


def types_reading(parameter: str) -> tuple[str, ...]:
    """The registered types whose reader takes ``parameter`` (:attr:`Reader.parameters`)."""
    return tuple(
        n for n, mt in MESSAGE_TYPES.items() if parameter in READERS[mt.reader].parameters
    )


class TypeNames(Collection[str]):
    """The names of the registered types that ``keep`` accepts, in registration order: a live view
    (the schema's choices), so a type registered after the schema was imported is among them."""

    def __init__(self, keep: Callable[[MessageType], bool] = lambda mt: True):
        self._keep = keep

    def __iter__(self) -> Iterator[str]:
        return iter([n for n, mt in MESSAGE_TYPES.items() if self._keep(mt)])

    def __contains__(self, name: object) -> bool:
        mt = MESSAGE_TYPES.get(name) if isinstance(name, str) else None
        return mt is not None and self._keep(mt)

    def __len__(self) -> int:
        return len(list(iter(self)))

    def __repr__(self) -> str:
        return repr(tuple(self))


ORIENTATION_TYPES = TypeNames(lambda mt: mt.orientation is not None)
"""The types an orientation source may have."""

NAVSAT = 'sensor_msgs/msg/NavSatFix'
"""A GNSS fix: latitude, longitude, altitude, measured as ``position.x/y/z`` in the local frame
(:class:`~mm_estimator.io.messages.NavSatReader`)."""

# ----------------------------------------------------------------------------- the supported types


def _pose(prefix: str, cov: str | None, frame: str = HEADER) -> tuple[Field, Field]:
    return (
        vector(f'{prefix}position', cov, 0, frame),
        quaternion(f'{prefix}orientation', cov, 3, frame),
    )


def _twist(prefix: str, cov: str | None, frame: str = HEADER) -> tuple[Field, Field]:
    return vector(f'{prefix}linear', cov, 0, frame), vector(f'{prefix}angular', cov, 3, frame)


for _mt in (
    MessageType(
        'geometry_msgs/msg/PoseWithCovarianceStamped',
        (*_pose('pose.pose.', 'pose.covariance'), covariance('pose.covariance', 6)),
        doc='a pose with its 6×6 covariance (x y z roll pitch yaw)',
    ),
    MessageType('geometry_msgs/msg/PoseStamped', _pose('pose.', None), doc='a pose'),
    MessageType('geometry_msgs/msg/PointStamped', (vector('point'),), doc='a position'),
    MessageType(
        'geometry_msgs/msg/TwistWithCovarianceStamped',
        (*_twist('twist.twist.', 'twist.covariance'), covariance('twist.covariance', 6)),
        doc='a twist with its 6×6 covariance',
    ),
    MessageType(
        'nav_msgs/msg/Odometry',
        (
            *_pose('pose.pose.', 'pose.covariance'),
            covariance('pose.covariance', 6),
            *_twist('twist.twist.', 'twist.covariance', CHILD),
            covariance('twist.covariance', 6),
        ),
        child_frame_id=True,
        orientation='pose.pose.orientation',
        doc='pose in `header.frame_id`, twist in `child_frame_id` (REP 105)',
    ),
    MessageType(
        'sensor_msgs/msg/Imu',
        (
            quaternion('orientation', 'orientation_covariance'),
            covariance('orientation_covariance', 3),
            vector('angular_velocity', 'angular_velocity_covariance'),
            covariance('angular_velocity_covariance', 3),
            vector('linear_acceleration', 'linear_acceleration_covariance'),
            covariance('linear_acceleration_covariance', 3),
        ),
        orientation='orientation',
        doc='orientation, angular velocity, linear acceleration, each with its 3×3 covariance',
    ),
    MessageType(
        NAVSAT,
        (
            integer('status.status', -1),
            integer('status.service', 2),
            double('latitude'),
            double('longitude'),
            double('altitude'),
            covariance('position_covariance', 3),
            integer('position_covariance_type', 1),
        ),
        reader='navsat',
        computed=(vector('position', 'position_covariance'),),
        doc='a GNSS fix, measured as `position` in the local frame (`datum`, `yaw_offset`, '
        '`lever_arm`)',
    ),
):
    register_message_type(_mt)
