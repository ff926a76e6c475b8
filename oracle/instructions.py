"""What "better" means for the task: the text above the clips and on a person's first visit.

`oracle.human_instructions` names a Markdown file; without one, the task's built-in text (one
for every preset's task and the tasks the tests label), else its family's. The Markdown is
turned into HTML here, with everything escaped first, so a file can never put a script on
the page: headings, paragraphs, lists, **bold**, *emphasis* and `code`, nothing else.
"""

from __future__ import annotations

import html
import re
from pathlib import Path

FAMILY_TEXT = {
    "dmc": "A DeepMind Control Suite task: the reward is how closely the body does what the task "
    "names, step by step. Prefer the clip that spends more of its time doing that.",
    "metaworld": "A Meta-World robot-arm task: the reward grows as the arm reaches the object, "
    "grasps or pushes it, and brings it to the goal. Prefer the clip that gets further along.",
    "gym": "A Gym control task: the reward is the task's own score per step. Prefer the clip that "
    "scores better throughout.",
}

TASK_TEXT = {
    "dmc:cartpole-swingup": "**Swing the pole up and keep it there.** Better: the pole is upright "
    "(pointing up) for more of the clip, with the cart near the centre. A pole that swings higher "
    "is better than one hanging down; a pole balanced still is best.",
    "dmc:quadruped-walk": "**Walk forward.** Better: the four-legged body moves forward faster "
    "(up to walking speed) while staying upright. Falling over, or moving but not forward, is worse.",
    "dmc:walker-walk": "**Walk forward upright.** Better: the two-legged body stays up with its torso "
    "high and moves forward. Falling or standing still is worse.",
    "metaworld:sweep-into": "**Sweep the puck into the hole.** Better: the arm reaches the puck and "
    "pushes it towards the hole in the table; the puck in the hole is best. An arm waving away "
    "from the puck is worse.",
    "gym:Pendulum-v1": "**Swing the pendulum up and hold it upright** with as little effort as "
    "possible. Better: upright for longer, turning slowly.",
}


def instructions(task: str, path: str = "") -> dict[str, str]:
    """{"title", "html", "source"} for the page; a missing file is an error at start-up."""
    if path:
        file = Path(path)
        if not file.is_file():
            raise FileNotFoundError(f"oracle.human_instructions: no file {path}")
        text, source = file.read_text(encoding="utf-8"), str(file)
    else:
        family = task.split(":", 1)[0]
        text = TASK_TEXT.get(task) or FAMILY_TEXT.get(family, "Prefer the clip that does the task better.")
        source = "built-in"
    return {"title": f"What counts as better on {task}", "html": markdown(text), "source": source}


def markdown(text: str) -> str:
    """A small, safe subset of Markdown as HTML."""
    blocks, items = [], []

    def close_list() -> None:
        if items:
            blocks.append("<ul>" + "".join(f"<li>{i}</li>" for i in items) + "</ul>")
            items.clear()

    for para in re.split(r"\n\s*\n", text.strip()):
        for line in para.splitlines():
            if m := re.match(r"^\s*[-*]\s+(.*)", line):
                items.append(_inline(m.group(1)))
                continue
            close_list()
            if m := re.match(r"^(#{1,3})\s+(.*)", line):
                level = len(m.group(1)) + 2  # h3..h5: below the page's own headings
                blocks.append(f"<h{level}>{_inline(m.group(2))}</h{level}>")
            elif line.strip():
                blocks.append(f"<p>{_inline(line.strip())}</p>")
        close_list()
    return "\n".join(blocks)


def _inline(text: str) -> str:
    out = html.escape(text)
    out = re.sub(r"`([^`]+)`", r"<code>\1</code>", out)
    out = re.sub(r"\*\*([^*]+)\*\*", r"<strong>\1</strong>", out)
    return re.sub(r"\*([^*]+)\*", r"<em>\1</em>", out)
