"""viewer.progressive: the render resolution while moving (from the throughput) and when still."""

from __future__ import annotations

from viewer.progressive import SETTLE_SECONDS, Motion, Progressive


def test_progressive_sizes_follow_scale_and_throughput():
    policy = Progressive(scale=0.5)
    assert policy.full_size((200, 100)) == (100, 50)
    assert policy.interactive_size((200, 100)) == (25, 12)  # no measurement yet: ¼ per side
    policy.measured(pixels=5000, seconds=1.0)  # 5000 px/s · 0.06 s = 300 px of 5000
    assert policy.interactive_size((200, 100)) == (24, 12)  # √(300 / 5000) per side
    policy.measured(pixels=10**9, seconds=1.0)
    assert policy.interactive_size((200, 100)) == (100, 50)  # fast enough: full while moving
    policy.finer(), policy.finer(), policy.finer()
    assert policy.scale == 1.0
    for _ in range(20):
        policy.coarser()
    assert policy.full_size((200, 100)) == (6, 3)  # 1/32 at the least


def test_full_size_follows_the_window_and_moving_frames_shrink_to_a_sixteenth():
    policy = Progressive()  # the window's default: scale 1, the window's own size
    assert policy.full_size((800, 600)) == (800, 600)
    policy.measured(pixels=1000, seconds=1.0)  # very slow: 60 px per moving frame
    assert policy.interactive_size((800, 600)) == (50, 38)  # 1/16 per side at the least
    policy.coarser()
    assert policy.full_size((800, 600)) == (566, 424)  # half the pixels


def test_a_refinement_runs_in_blocks_of_about_twenty_milliseconds():
    policy = Progressive()
    assert policy.refine_block_rays(8192) == 8192  # nothing measured: the pipeline's own
    policy.measured(pixels=100_000, seconds=1.0)  # 100 k px/s · 0.02 s = 2000 rays
    assert policy.refine_block_rays(8192) == 2000
    assert policy.refine_block_rays(1000) == 1000  # never larger than the pipeline's
    policy = Progressive()
    policy.measured(pixels=10, seconds=1.0)  # very slow (the course NeRF): a floor of 256
    assert policy.refine_block_rays(8192) == 256
    assert policy.refine_block_rays(100) == 100


def test_motion_counts_a_drag_as_a_move_only_once_it_changes_the_view():
    motion = Motion()
    assert motion.update("a", False, 10.0)  # the first view: a change
    assert not motion.update("a", False, 10.0 + SETTLE_SECONDS)  # still long enough
    assert not motion.update("a", True, 11.0)  # the button pressed, nothing moved yet
    assert motion.update("b", True, 11.01)  # the drag moved the view: a new move
    assert motion.update("b", True, 12.0)  # held still mid-drag: still moving
    assert not motion.update("b", False, 12.0 + SETTLE_SECONDS)
    assert motion.moves == [10.0, 11.01] and motion.moved_at == 11.01


def test_moving_frames_are_sized_from_what_moving_frames_took():
    """A small frame pays a fixed cost per frame that a full-size one spreads thin: once a
    moving frame has been measured (request to shown), the next is sized from its rate, not
    from the refinements' faster one."""
    policy = Progressive()
    policy.measured(pixels=500_000, seconds=1.0)  # refinements: 500 k px/s -> 173² moving
    assert policy.interactive_size((400, 400)) == (173, 173)
    policy.measured(pixels=200 * 200, seconds=0.06, moving_seconds=0.32)  # it took 320 ms
    assert policy.interactive_size((400, 400)) == (87, 87)  # 125 k px/s · 0.06 s = 87²
    assert policy.pixels_per_second > 500_000  # the stages' rate still sizes refine blocks


def test_moving_frames_at_fewer_samples_count_as_that_share_of_a_still_frame():
    """A moving frame at half the samples a ray does twice the pixels a second; refinement
    blocks (all the samples) are sized from the still frames' rate all the same."""
    policy = Progressive()
    policy.measured(pixels=100_000, seconds=1.0, moving_seconds=1.0, sample_share=0.5)
    assert policy.pixels_per_second == 50_000  # in still frames' pixels
    assert policy.refine_block_rays(8192) == 1000
    assert policy.moving_pixels_per_second == 100_000  # the moving frames' own rate
