"""The editor page end to end in headless Chromium (Debian's package driven by Playwright): a person drags
a box corner of the agent's proposal and approves it, and the agent acts on exactly that sketch; a person
annotates one subtask of a dataset episode and it is read back from the dataset.

Set $SKETCHER_EDITOR_SCREENSHOTS=DIR to keep screenshots of both modes (docs/editor_*.png come from it)."""

import os
import threading
from pathlib import Path

import jax
import numpy as np
import pytest

from sketcher_jax.agent import SketchAgent
from sketcher_jax.data.episodes import EpisodeReader, Subtask
from sketcher_jax.data.samples import SKETCH_PREFIX
from sketcher_jax.editor import EditorApp, EditorServer, LiveEditor
from sketcher_jax.sketch import Sketch, to_arrays
from sketcher_jax.text import format_reasoning
from tests.editor._helpers import S, ScriptedPolicy, make_dataset, scene

PROPOSED = Sketch(
    boxes=((12, 28, 24, 40),),
    points=((18, 34),),
    star_points=((40, 30),),
    arrows=((18, 34, 40, 30),),
)
EDITED = PROPOSED.replace(boxes=((12, 28, 26, 43),))
SHOTS = os.environ.get("SKETCHER_EDITOR_SCREENSHOTS")


def shot(page, name):
    if SHOTS:
        Path(SHOTS).mkdir(parents=True, exist_ok=True)
        page.screenshot(path=str(Path(SHOTS) / name), full_page=True)


def canvas_point(page, x, y):
    """Page coordinates of image pixel (x, y) on the editor canvas."""
    box = page.locator("#canvas").bounding_box()
    w = float(page.locator("#canvas").get_attribute("data-width"))
    return box["x"] + x * box["width"] / w, box["y"] + y * box["width"] / w


def drag(page, start, end):
    page.mouse.move(*canvas_point(page, *start))
    page.mouse.down()
    page.mouse.move(*canvas_point(page, *end), steps=6)
    page.mouse.up()


@pytest.fixture
def page(browser):
    ctx = browser.new_context(viewport={"width": 1180, "height": 900})
    pg = ctx.new_page()
    # Generous waits: the agent's first decision and the server share two cores with the other tests.
    pg.set_default_timeout(120_000)
    errors = []
    pg.on("pageerror", errors.append)
    yield pg
    ctx.close()
    assert not errors, f"javascript errors: {errors}"


def test_live_drag_a_box_corner_and_the_agent_acts_on_exactly_that_sketch(page):
    policy = ScriptedPolicy()
    policy.gates = [[True], [False]]
    policy.texts = {
        0: [format_reasoning("I see three blocks.", "pick the red block", "it is left", PROPOSED)]
    }
    live = LiveEditor(approve_after=None)  # wait for the person
    seen = []

    def on_sketch(i, observation, proposed):
        seen.append(("proposed", proposed))
        out = live(i, observation, proposed)
        seen.append(("approved", out))
        return out

    server = EditorServer(EditorApp(live=live), port=0).start()
    try:
        agent = SketchAgent(policy, action_dim=5, on_sketch=on_sketch)
        agent.reset(["stack the red block on the blue block"], jax.random.key(0))
        base = scene()[None]
        result = {}
        worker = threading.Thread(
            target=lambda: result.update(chunk=agent.act_chunk(base, base, np.zeros((1, 13), np.float32)))
        )
        worker.start()
        page.goto(server.url)
        page.wait_for_selector("#live-form:not(.hidden)")
        page.wait_for_function("window.editor.img !== null && window.editor.prims.length === 4")
        assert page.inner_text("#countdown") == "waiting for you"
        assert page.input_value("#subtask") == "pick the red block"
        drag(page, (24, 40), (26, 43))  # the box's bottom-right corner
        page.wait_for_selector("[data-testid=prim-0] >> text=[12, 28, 26, 43]")
        page.fill("#subtask", "pick the red block by its left side")
        shot(page, "editor_live.png")
        assert worker.is_alive()  # the agent waits for the approval
        page.click("#approve")
        worker.join(120)
        assert not worker.is_alive()
        page.wait_for_selector("#live-wait:not(.hidden)")
    finally:
        server.stop()
    assert seen == [("proposed", PROPOSED), ("approved", (EDITED, "pick the red block by its left side"))]
    m = agent.memory[0]
    assert m.sketch == EDITED and m.subtask == "pick the red block by its left side"
    assert agent.counts["hitl_corrections"].tolist() == [1] and result["chunk"].shape == (1, 4, 5)
    # The decision that produced the actions saw the edited sketch (rendered onto the reference view).
    last = policy.batches[-1]
    want = to_arrays(EDITED, policy.sketch_spec, width=S, height=S)
    np.testing.assert_array_equal(last[SKETCH_PREFIX + "boxes"][0], want.boxes)
    assert last["sketch_valid"].tolist() == [True]
    assert live.resolved[0].resolved_by == "person"


def test_annotate_one_subtask_and_read_it_back(page, tmp_path):
    path = make_dataset(tmp_path / "data")
    server = EditorServer(EditorApp(dataset=str(path)), port=0).start()
    try:
        page.goto(server.url)
        page.wait_for_selector("#annotate:not(.hidden)")
        page.select_option("#episode", "1")
        page.wait_for_function("window.editor.img !== null")
        for _ in range(3):
            page.click("#next")
        page.wait_for_selector("#step-label >> text=3 / 11")
        page.click("#split")
        page.wait_for_selector("[data-testid=subtask-0] >> text=[3, 12)")
        page.click("#save")  # no text yet: the server refuses and says why
        page.wait_for_selector("#status.err >> text=empty text")
        page.fill("#subtext", "pick up the red block")
        page.click("[data-tool=bbox]")
        drag(page, (10, 12), (30, 40))
        page.click("[data-tool=point]")
        page.mouse.click(*canvas_point(page, 20, 25))
        page.click("[data-tool=rotation]")
        page.mouse.click(*canvas_point(page, 44, 20))
        page.click("[data-testid=prim-2] >> text=×")  # delete the rotation again
        page.wait_for_selector("[data-testid=subtask-0] >> text=2 primitive(s)")
        page.click("#save")
        page.wait_for_selector("#status >> text=Saved episode 1: 1 subtask(s).")
        shot(page, "editor_annotate.png")
    finally:
        server.stop()
    reader = EpisodeReader(path)
    assert reader.info["name"] == "editor-test" and len(reader) == 2
    assert reader[0].annotation is None
    ann = reader[1].annotation
    assert ann.subtasks == (
        Subtask(3, 12, "pick up the red block", '{"bbox": [[10, 12, 30, 40]], "point": [[20, 25]]}'),
    )
    np.testing.assert_array_equal(
        reader[1].base_rgb, EpisodeReader(make_dataset(tmp_path / "again"))[1].base_rgb
    )
