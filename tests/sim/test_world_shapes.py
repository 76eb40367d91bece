"""World's cylinders and compound bodies, on real pybullet: where bodies made of them come
to rest, what Bullet holds as their inertia, and the errors for malformed parts."""

import math

import pytest

from pipeline.sim.bullet import Part, World, quaternion_from_euler

BALL = 0.01  # radius of the probe balls dropped on the shapes (m)


@pytest.fixture
def world():
    w = World(1 / 240, 50)
    yield w
    w.close()


def _drop_ball(w: World, x: float, y: float, z: float = 0.15) -> int:
    return w.add_body(w.sphere_shape(BALL), 0.01, (x, y, z))


def test_a_standing_cylinder_rests_on_its_base_with_a_solid_cylinders_inertia(world):
    r, h, m = 0.03, 0.1, 0.2
    body = world.add_body(world.cylinder_shape(r, h), m, (0.0, 0.0, h / 2 + 0.002))
    world.step(240)
    assert world.position(body)[2] == pytest.approx(h / 2, abs=1e-3)
    ixx, iyy, izz = world.local_inertia(body)
    assert ixx == pytest.approx(m * (3 * r * r + h * h) / 12, rel=1e-9) and iyy == pytest.approx(ixx)
    assert izz == pytest.approx(m * r * r / 2, rel=1e-9)


def test_a_static_cylinders_top_and_radius_are_where_the_sizes_say(world):
    r, h = 0.04, 0.06
    world.add_body(world.cylinder_shape(r, h), 0.0, (0.0, 0.0, h / 2))
    on_top = _drop_ball(world, r - 2 * BALL, 0.0)
    beside = _drop_ball(world, 0.0, r + 2 * BALL)
    world.step(480)
    assert world.position(on_top)[2] == pytest.approx(h + BALL, abs=1e-4)
    assert world.position(beside)[2] == pytest.approx(BALL, abs=1e-4)


def _ring(radius: float, wall: float, height: float, segments: int) -> list[Part]:
    """A hollow ring of `segments` wall slabs around the z axis (the docs' example)."""
    half_width = radius * math.tan(math.pi / segments) + wall / 2  # neighbouring slabs overlap
    return [
        Part.box((wall / 2, half_width, height / 2), (radius * math.cos(a), radius * math.sin(a), 0.0),
                 quaternion_from_euler(0.0, 0.0, a))
        for a in (2 * math.pi * i / segments for i in range(segments))
    ]


def test_a_hollow_ring_lets_a_ball_through_its_hole_and_holds_one_on_its_wall(world):
    radius, wall, height = 0.05, 0.01, 0.02
    world.add_body(world.compound_shape(_ring(radius, wall, height, 16)), 0.0, (0.0, 0.0, height / 2))
    through = _drop_ball(world, 0.0, 0.0)
    on_wall = [_drop_ball(world, radius * math.cos(a), radius * math.sin(a)) for a in (0.3, 2.0, 4.1)]
    world.step(480)
    assert world.position(through)[2] == pytest.approx(BALL, abs=1e-4)
    for ball in on_wall:
        assert world.position(ball)[2] == pytest.approx(height + BALL, abs=1e-3)


def test_a_parts_orientation_turns_it_in_the_bodys_frame(world):
    # One long bar along x, turned a quarter about z: it lies along y.
    bar = Part.box((0.1, 0.01, 0.01), (0.0, 0.0, 0.0), quaternion_from_euler(0.0, 0.0, math.pi / 2))
    world.add_body(world.compound_shape([bar]), 0.0, (0.0, 0.0, 0.01))
    on_bar = _drop_ball(world, 0.0, 0.08)
    off_bar = _drop_ball(world, 0.08, 0.0)
    world.step(480)
    assert world.position(on_bar)[2] == pytest.approx(0.02 + BALL, abs=1e-4)
    assert world.position(off_bar)[2] == pytest.approx(BALL, abs=1e-4)


def test_a_dynamic_dumbbell_rests_on_its_balls_with_its_bounding_boxs_inertia(world):
    r, half_length, m = 0.02, 0.05, 0.1
    shape = world.compound_shape([
        Part.sphere(r, (-half_length, 0.0, 0.0)),
        Part.sphere(r, (half_length, 0.0, 0.0)),
        Part.cylinder(0.005, 2 * half_length, orientation=quaternion_from_euler(0.0, math.pi / 2, 0.0)),
    ])
    body = world.add_body(shape, m, (0.0, 0.0, 0.1))
    world.step(480)
    (x, y, z), _ = world.pose(body)
    assert z == pytest.approx(r, abs=1e-4)
    # Bullet's compound rule: a solid box filling the bounding box (2 (l + r)) x 2r x 2r.
    lx, ly, lz = 2 * (half_length + r), 2 * r, 2 * r
    assert world.local_inertia(body) == pytest.approx(
        (m * (ly * ly + lz * lz) / 12, m * (lx * lx + lz * lz) / 12, m * (lx * lx + ly * ly) / 12), rel=1e-9)


@pytest.mark.parametrize("make, message", [
    (lambda: Part("cone", (0.1,)), "box, a sphere or a cylinder"),
    (lambda: Part.box((0.1, 0.1)), "box takes 3 positive"),
    (lambda: Part.sphere(0.0), "sphere takes 1 positive"),
    (lambda: Part.cylinder(0.1, -0.2), "cylinder takes 2 positive"),
    (lambda: Part.cylinder(0.1, float("nan")), "cylinder takes 2 positive"),
    (lambda: Part.box((0.1, 0.1, 0.1), (0.0, 0.0)), "pose is"),
])
def test_malformed_parts_are_refused(make, message):
    with pytest.raises(ValueError, match=message):
        make()


def test_an_empty_compound_and_a_flat_cylinder_are_refused(world):
    with pytest.raises(ValueError, match="at least one part"):
        world.compound_shape([])
    with pytest.raises(ValueError, match="cylinder takes 2 positive"):
        world.cylinder_shape(0.05, 0.0)


def test_a_compounds_parts_keep_their_sizes_and_offsets(world):
    # The body's origin on the table; a cylinder post and a box pillar beside it, each
    # lifted by its half height.
    post = Part.cylinder(0.03, 0.06, (0.0, 0.0, 0.03))
    pillar = Part.box((0.01, 0.01, 0.05), (0.1, 0.0, 0.05))
    world.add_body(world.compound_shape([post, pillar]), 0.0, (0.0, 0.0, 0.0))
    on_post = _drop_ball(world, 0.01, 0.0, 0.2)
    on_pillar = _drop_ball(world, 0.1, 0.0, 0.2)
    world.step(480)
    assert world.position(on_post)[2] == pytest.approx(0.06 + BALL, abs=1e-4)
    assert world.position(on_pillar)[2] == pytest.approx(0.1 + BALL, abs=1e-4)


def test_box_shapes_are_made_once_per_scale_at_the_scaled_size(world):
    from pipeline.sim.scene import BoxShapes

    shapes = BoxShapes(world, (0.02, 0.02, 0.03))
    one, half = shapes(1.0), shapes(0.5)
    assert shapes(1.0) == one and shapes(0.5) == half and one != half  # a cache, one shape a scale
    # a body of each rests on the table at its half height (z): the shape is the scaled box
    a = world.add_body(one, 0.1, (0.0, 0.0, 0.05))
    b = world.add_body(half, 0.1, (0.2, 0.0, 0.05))
    world.step(480)
    assert world.position(a)[2] == pytest.approx(0.03, abs=1e-3)
    assert world.position(b)[2] == pytest.approx(0.015, abs=1e-3)
