"""The paper's label study (Sec. "VLM Label Quality", Table 1), for any labeler backend.

    make label-study TASK=button-press                         # the oracle, at the machine's profile
    make label-study TASK=all BACKEND=vllm MODEL=/models/Ovis2-16B
    make label-study TASK=microwave ARGS="labeler.profile=table1"     # the simulated VLM of Table 1
    python -m experiments.label_study --task door-open --profile cpu [--pairs 2000] [labeler.x=y ...]

Protocol, as the paper's: scripted-expert rollouts that reach the goal, 100 images per task — two
trajectories for Meta-World, three for microwave, four for top-burner and light-switch — and all
10,000 ordered pairs of them, both orders and each image with itself; ground truth by the oracle's
rule (object-to-goal first, then gripper-to-object; an image with itself is "no preference").
Our scripted experts need more steps than the paper's 50 to reach the goal (Meta-World ≈ 57–91,
Kitchen ≈ 34–56), so each trajectory runs from reset to its first goal state and its images are
that many frames taken evenly along it, first and goal frame included: every image set spans the
whole of task progress, as the paper's does.

The pairs are asked through the labeler service — the same service, backends, label cache and
batching as training (``services.labeler``, started here on its own router unless ``--connect``
names a running one) — ``--batch`` pairs per query. Every answer is appended to
``answers.csv`` as it comes, so a killed study continues where it stopped and never asks a pair
twice. ``--pairs N`` asks a fixed random subset (a slow CPU model).

Writes, under ``runs/label-study/<task>/``: ``report.md`` and ``stats.csv`` (the paper's rows —
total, prefers image 1, prefers image 2, no preference, accuracy excluding no preference — and
the order bias, the accuracy of always answering the majority side, the agreement between the two
orders of a pair), ``confusion.csv``, ``answers.csv``, ``images.npz`` and ``disagreed.png`` (the
wrong answers whose truth was clearest, with the model's text); and under ``runs/label-study/``:
``table.md`` / ``table.csv``, every task studied side by side with the paper's numbers beneath.
"""

from __future__ import annotations

import argparse
import csv
import math
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from common.bus import credentials
from common.config import Config, ConfigError, load_config, resolve_profile
from common.envs import TASKS, TaskEnv, task_spec
from common.labeling.oracle import NO_PREFERENCE, TABLE1, pair_truth, truth_vector
from common.protocol import keys
from common.protocol.messages import LabelReply, LabelRequest
from common.runtime import ServiceFailure

ROOT = Path(__file__).resolve().parent.parent
IMAGES = 100
TRAJECTORIES = {"microwave": 3, "top-burner": 4, "light-switch": 4}     # Meta-World: 2 (the paper)
MAX_EXPERT_STEPS = 300
LABELER_NAME = "label-study"


def trajectories(task: str) -> int:
    return TRAJECTORIES.get(task, 2)


@dataclass
class StudySet:
    images: np.ndarray      # (100, H, W, 3) uint8
    truth: np.ndarray       # (100, 2) float32 [obj_to_goal, grip_to_obj]
    episode: np.ndarray     # (100,) which trajectory
    step: np.ndarray        # (100,) its env step (0 = reset)
    goal_steps: list[int]   # each trajectory's first goal step


def study_set(task: str, image_size: int, seed: int = 0) -> StudySet:
    """100 images of scripted-expert trajectories from reset to the goal, evenly spaced along each."""
    n_traj = trajectories(task)
    per = [IMAGES // n_traj + (k < IMAGES % n_traj) for k in range(n_traj)]     # 50 50 / 34 33 33 / 25 ×4
    images, truth, episode, step, goals = [], [], [], [], []
    with TaskEnv(task, image_size=image_size, seed=seed, render=True) as env:
        for k, count in enumerate(per):
            obs, image, t = env.reset()
            frames, truths = [image], [t]
            for _ in range(MAX_EXPERT_STEPS):
                s = env.step(env.expert_action(obs))
                obs = s.obs
                frames.append(s.image)
                truths.append(s.truth)
                if s.success:
                    break
            else:
                raise RuntimeError(f"the scripted expert of {task} did not reach the goal in {MAX_EXPERT_STEPS} steps")
            goals.append(len(frames) - 1)
            idx = np.unique(np.round(np.linspace(0, len(frames) - 1, count)).astype(int))
            if len(idx) < count:
                raise RuntimeError(f"{task}: trajectory {k} has {len(frames)} frames, fewer than the {count} needed")
            images += [frames[i] for i in idx]
            truth += [truth_vector(truths[i]) for i in idx]
            episode += [k] * count
            step += list(idx)
    return StudySet(np.stack(images), np.asarray(truth, np.float32), np.asarray(episode), np.asarray(step), goals)


def ordered_pairs(n: int = IMAGES) -> np.ndarray:
    """Every ordered pair (i, j) of n images, both orders and i = j: n² rows."""
    i, j = np.meshgrid(np.arange(n), np.arange(n), indexing="ij")
    return np.stack([i.ravel(), j.ravel()], 1)


def ground_truth(truth: np.ndarray, pairs: np.ndarray, tol: float) -> np.ndarray:
    out = pair_truth(truth[pairs[:, 0]], truth[pairs[:, 1]], tol)
    if None in out:
        raise ValueError("the label study needs every image's truth (an oracle's distances)")
    return np.array(out)


# ----------------------------------------------------------------------------- answers, resumable
ANSWER_FIELDS = ("i", "j", "label", "parsed", "answer")


def load_answers(path: Path) -> dict[tuple[int, int], tuple[int, bool, str]]:
    out: dict[tuple[int, int], tuple[int, bool, str]] = {}
    if path.exists():
        with open(path, newline="") as f:
            for row in csv.DictReader(f):
                try:
                    out[(int(row["i"]), int(row["j"]))] = (int(row["label"]), row["parsed"] == "1", row["answer"])
                except (KeyError, TypeError, ValueError):
                    continue          # a row cut short by a kill: asked again
    return out


def query(cfg: Config, task: str, s: StudySet, todo: np.ndarray, answers_path: Path, batch: int,
          labeler: str, timeout_s: float, alive=lambda: True) -> int:
    """Ask the labeler for every pair of ``todo``, ``batch`` per query, appending each answer as it comes."""
    from common.bus.transport import Bus

    bus = Bus(cfg.zenoh, f"label-study.{task}", "potential_trainer")
    _cut_partial_line(answers_path)
    new = not answers_path.exists() or answers_path.stat().st_size == 0
    asked, t0, last = 0, time.monotonic(), time.monotonic()
    try:
        with open(answers_path, "a", newline="") as f:
            w = csv.writer(f)
            if new:
                w.writerow(ANSWER_FIELDS)
            for k in range(0, len(todo), batch):
                part = todo[k:k + batch]
                req = LabelRequest(run=f"label-study.{task}", request_id=f"{task}-{k}-{time.time_ns()}", task=task,
                                   goal=task_spec(task).goal, images0=s.images[part[:, 0]], images1=s.images[part[:, 1]],
                                   truth0=s.truth[part[:, 0]], truth1=s.truth[part[:, 1]])
                reply = _ask(bus, labeler, req, timeout_s, alive)
                parsed = reply.parsed or [True] * len(reply.labels)
                texts = reply.answers or [""] * len(reply.labels)
                for (i, j), y, p, text in zip(part, reply.labels, parsed, texts):
                    w.writerow([int(i), int(j), int(y), int(bool(p)), text])
                f.flush()
                asked += len(part)
                if time.monotonic() - last > 10 or asked == len(todo):
                    rate = asked / max(time.monotonic() - t0, 1e-9)
                    print(f"  {task}: {asked}/{len(todo)} pairs asked ({rate:.1f}/s, "
                          f"~{(len(todo) - asked) / max(rate, 1e-9) / 60:.1f} min left)", flush=True)
                    last = time.monotonic()
    finally:
        bus.close()
    return asked


def _cut_partial_line(path: Path) -> None:
    """A study killed mid-write leaves a last line without its newline: cut it (that pair is asked again)."""
    if not path.exists() or path.stat().st_size == 0:
        return
    data = path.read_bytes()
    if not data.endswith(b"\n"):
        with open(path, "r+b") as f:
            f.truncate(data.rfind(b"\n") + 1)


def _ask(bus, labeler: str, req: LabelRequest, timeout_s: float, alive) -> LabelReply:
    deadline = time.monotonic() + timeout_s
    while True:
        reply = bus.request(keys.labeler_queries(labeler), req, LabelReply, min(timeout_s, 60.0))
        if reply is not None and reply.request_id == req.request_id and len(reply.labels) == len(req.images0):
            return reply
        if not alive():
            raise SystemExit("error: the labeler exited; the answers so far are kept — see its log, then run the "
                             "same command again")
        if time.monotonic() > deadline:
            raise SystemExit(f"error: no answer from the labeler {labeler!r} within {timeout_s:.0f}s "
                             f"({bus.last_error or 'no reply'})")
        time.sleep(0.5)


# ----------------------------------------------------------------------------- analysis
def analyse(pairs: np.ndarray, truth: np.ndarray, labels: np.ndarray, parsed: np.ndarray) -> dict[str, float]:
    """The paper's Table 1 rows and what they leave out, over the pairs asked."""
    answered = parsed & (labels != NO_PREFERENCE)
    n1, n2 = int((parsed & (labels == 0)).sum()), int((parsed & (labels == 1)).sum())
    out = {"total": float(len(pairs)), "prefers_image_1": float(n1), "prefers_image_2": float(n2),
           "no_preference": float((parsed & (labels == NO_PREFERENCE)).sum()), "no_label": float((~parsed).sum()),
           # as the paper: over the answered pairs, an image with itself (truth −1) answered 0/1 is wrong
           "accuracy": float((labels[answered] == truth[answered]).mean()) if answered.any() else math.nan,
           "order_bias": (n2 - n1) / (n1 + n2) if n1 + n2 else math.nan,
           # always answering the side the truth names more often (the paper's 49.5 %: 4,950 of 10,000)
           "majority_baseline": max((truth == 0).sum(), (truth == 1).sum()) / len(pairs)}
    index = {(int(i), int(j)): k for k, (i, j) in enumerate(pairs)}
    agree = both = kept = kept_right = asked_twice = 0
    for (i, j), k in index.items():          # the two orders of one pair: do they name the same image?
        r = index.get((j, i))
        if i < j and r is not None:
            asked_twice += 1
            if answered[k] and answered[r]:
                both += 1
                agree += int(labels[k] == 1 - labels[r])
                if labels[k] == 1 - labels[r]:        # labeler.order=both keeps this label (both_orders)
                    kept += 1
                    kept_right += int(labels[k] == truth[k])
    out["order_agreement"] = agree / both if both else math.nan
    out["order_pairs"] = float(both)
    # labeler.order=both on these same answers, at equal VLM calls: each pair i < j asked twice
    decisive = int(answered.sum())
    out["single_usable_per_call"] = decisive / len(pairs)
    if asked_twice:
        out["both_usable_per_call"] = kept / (2 * asked_twice)
        out["both_accuracy"] = kept_right / kept if kept else math.nan
    return out


def confusion(truth: np.ndarray, labels: np.ndarray, parsed: np.ndarray) -> list[list[int]]:
    """Rows: truth 0, 1, −1; columns: answered 0, 1, −1, no label."""
    cols = [(parsed & (labels == 0)), (parsed & (labels == 1)), (parsed & (labels == NO_PREFERENCE)), ~parsed]
    return [[int(((truth == t) & c).sum()) for c in cols] for t in (0, 1, NO_PREFERENCE)]


ROWS = (("total", "total"), ("prefers_image_1", "pref. image 1"), ("prefers_image_2", "pref. image 2"),
        ("no_preference", "no preference"), ("accuracy", "accuracy (excl. no pref.)"))


def _fmt(key: str, v: float) -> str:
    if isinstance(v, float) and math.isnan(v):
        return "–"
    return f"{int(v):,}" if key in ("total", "prefers_image_1", "prefers_image_2", "no_preference") else f"{v:.3f}"


def write_task(folder: Path, task: str, s: StudySet, pairs: np.ndarray, truth: np.ndarray, labels: np.ndarray,
               parsed: np.ndarray, texts: list[str], backend: str) -> dict[str, float]:
    stats = analyse(pairs, truth, labels, parsed)
    with open(folder / "stats.csv", "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["task", "backend", "statistic", "value"])
        for k, v in stats.items():
            w.writerow([task, backend, k, v])
    cm = confusion(truth, labels, parsed)
    with open(folder / "confusion.csv", "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["truth", "answered_image_1", "answered_image_2", "answered_no_preference", "no_label"])
        for name, row in zip(("image 1", "image 2", "no preference"), cm):
            w.writerow([name, *row])
    paper = TABLE1.get(task)
    lines = [f"# Label study: {task}, {backend}", "",
             f"{len(pairs):,} ordered pairs of {len(s.images)} expert images ({trajectories(task)} trajectories, "
             f"goal reached at steps {', '.join(map(str, s.goal_steps))}), {s.images.shape[1]} px.", "",
             "| | ours | paper (Table 1) |", "|---|---|---|"]
    for key, name in ROWS:
        ref = "–" if paper is None else (_fmt(key, float(paper[3])) if key == "accuracy" else
                                         _fmt(key, float(10_000 if key == "total" else
                                                         paper[("prefers_image_1", "prefers_image_2", "no_preference").index(key)])))
        lines.append(f"| {name} | {_fmt(key, stats[key])} | {ref} |")
    lines += ["", f"- no label (an answer without one, or no answer): {int(stats['no_label']):,}",
              f"- order bias (n₂ − n₁)/(n₁ + n₂): {_fmt('order_bias', stats['order_bias'])} (0 unbiased; every pair "
              "is asked in both orders, so an unbiased labeler prefers each side equally often)",
              f"- chance baseline, always the majority side: {_fmt('majority_baseline', stats['majority_baseline'])}",
              f"- the two orders of a pair name the same image: {_fmt('order_agreement', stats['order_agreement'])} "
              f"(over {int(stats['order_pairs']):,} pairs answered both ways)",
              f"- `labeler.order=both` on these answers, at equal VLM calls: accuracy "
              f"{_fmt('accuracy', stats.get('both_accuracy', math.nan))} (single order "
              f"{_fmt('accuracy', stats['accuracy'])}), usable labels per call "
              f"{_fmt('accuracy', stats.get('both_usable_per_call', math.nan))} (single order "
              f"{_fmt('accuracy', stats['single_usable_per_call'])})", "",
              "Confusion (rows: truth; columns: answer):", "",
              "| truth \\ answer | image 1 | image 2 | no preference | no label |", "|---|---|---|---|---|"]
    for name, row in zip(("image 1", "image 2", "no preference"), cm):
        lines.append(f"| {name} | " + " | ".join(f"{v:,}" for v in row) + " |")
    if contact_sheet(folder / "disagreed.png", s, pairs, truth, labels, parsed, texts):
        lines += ["", "The wrong answers whose truth was clearest: `disagreed.png`."]
    (folder / "report.md").write_text("\n".join(lines) + "\n")
    return stats


def contact_sheet(path: Path, s: StudySet, pairs, truth, labels, parsed, texts, n: int = 12) -> bool:
    """The ``n`` wrong answers with the largest object-progress gap (the clearest truths), image pairs
    side by side with the answer, the truth and the model's text. False when nothing was wrong."""
    wrong = np.flatnonzero(parsed & (labels != truth) & (truth != NO_PREFERENCE))
    if not len(wrong):
        return False
    gap = np.abs(s.truth[pairs[wrong, 0], 0] - s.truth[pairs[wrong, 1], 0])
    chosen = wrong[np.argsort(-gap, kind="stable")[:n]]
    draw_pairs(path, [(s.images[pairs[k, 0]], s.images[pairs[k, 1]],
                       f"image 1: ep {s.episode[pairs[k, 0]]} step {s.step[pairs[k, 0]]}",
                       f"image 2: ep {s.episode[pairs[k, 1]]} step {s.step[pairs[k, 1]]}",
                       f"answered {LABEL_NAMES[int(labels[k])]}, truth {LABEL_NAMES[int(truth[k])]}", texts[k])
                      for k in chosen])
    return True


LABEL_NAMES = {0: "image 1", 1: "image 2", NO_PREFERENCE: "no preference"}


def draw_pairs(path: Path, rows: list[tuple[np.ndarray, np.ndarray, str, str, str, str]]) -> None:
    """A PNG sheet, one row per pair: image 1, image 2 (with their titles), then a verdict line and the
    answer text. Used by the label study and ``make show-labels``."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(len(rows), 3, figsize=(9, 2.4 * len(rows)), squeeze=False,
                             gridspec_kw={"width_ratios": [1, 1, 1.6]})
    for ax_row, (img1, img2, title1, title2, verdict, text) in zip(axes, rows):
        for ax, img, title in ((ax_row[0], img1, title1), (ax_row[1], img2, title2)):
            ax.imshow(img)
            ax.set_title(title, fontsize=8)
            ax.axis("off")
        ax_row[2].axis("off")
        text = (text or "").replace("\n", " ")
        ax_row[2].text(0, 0.95, verdict + "\n\n" + "\n".join(text[c:c + 48] for c in range(0, min(len(text), 288), 48)),
                       fontsize=7, va="top", family="monospace")
    fig.tight_layout()
    fig.savefig(path, dpi=80)
    plt.close(fig)


def write_table(root: Path) -> Path | None:
    """Every task studied under ``root``, side by side in the paper's layout, the paper's numbers beneath."""
    found = {}
    for task in TASKS:
        path = root / task / "stats.csv"
        if path.exists():
            with open(path, newline="") as f:
                rows = list(csv.DictReader(f))
            found[task] = ({r["statistic"]: float(r["value"]) for r in rows}, rows[0]["backend"] if rows else "")
    if not found:
        return None
    tasks = list(found)
    lines = ["| | " + " | ".join(tasks) + " |", "|---|" + "---|" * len(tasks)]
    with open(root / "table.csv", "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["row", "source", *tasks])
        for key, name in ROWS + (("order_bias", "order bias"), ("majority_baseline", "majority baseline"),
                                 ("order_agreement", "orders agree"), ("both_accuracy", "order=both: accuracy"),
                                 ("single_usable_per_call", "single: usable per call"),
                                 ("both_usable_per_call", "order=both: usable per call")):
            ours = [found[t][0].get(key, math.nan) for t in tasks]
            lines.append(f"| *{name}* | " + " | ".join(_fmt(key, v) for v in ours) + " |")
            w.writerow([key, "ours", *ours])
            if key in dict(ROWS):
                paper = [_paper(t, key) for t in tasks]
                lines.append("| ↳ paper | " + " | ".join(_fmt(key, v) for v in paper) + " |")
                w.writerow([key, "paper", *paper])
    backends = sorted({b for _, b in found.values()})
    (root / "table.md").write_text(f"# Label study ({', '.join(backends)}); the paper's Table 1 beneath each row\n\n"
                                   + "\n".join(lines) + "\n")
    return root / "table.md"


def _paper(task: str, key: str) -> float:
    if task not in TABLE1:
        return math.nan
    c1, c2, cn, acc = TABLE1[task]
    return {"total": 10_000.0, "prefers_image_1": c1, "prefers_image_2": c2, "no_preference": cn, "accuracy": acc}[key]


# ----------------------------------------------------------------------------- the command
def start_labeler(cfg: Config, profile: str, overrides: list[str], log_path: Path) -> subprocess.Popen:
    from common.runtime import free_port
    from experiments.cell import die_with_parent

    endpoint = f"tcp/127.0.0.1:{free_port()}"
    cfg.zenoh.connect = [endpoint]
    # closed, as every labeler's router: the study's and its labeler's sessions log in with the credentials of the
    # study's folder (<out>/.credentials, made once), unless zenoh.auth=none opens both
    login = ["zenoh.auth=none"] if cfg.zenoh.auth == "none" else [f"zenoh.credentials={cfg.zenoh.credentials}"]
    cmd = [sys.executable, "-m", "services.labeler", "--router", "--profile", profile, f"labeler.name={LABELER_NAME}",
           f"zenoh.router_listen=[{endpoint}]", f"zenoh.connect=[{endpoint}]", "run.follow_launcher=false", *login,
           *[o for o in overrides if o.startswith(("labeler.", "env.task="))]]
    log = open(log_path, "ab")
    proc = subprocess.Popen(cmd, cwd=ROOT, stdout=log, stderr=subprocess.STDOUT, preexec_fn=die_with_parent)
    log.close()
    return proc


def _listening(proc: subprocess.Popen, endpoint: str, timeout_s: float) -> bool:
    """Until the labeler's router listens (True), or the labeler ends or the time is up (False)."""
    from common.runtime import endpoint_free

    deadline = time.monotonic() + timeout_s
    while proc.poll() is None and time.monotonic() < deadline:
        if not endpoint_free(endpoint):
            return True
        time.sleep(0.1)
    return proc.poll() is None and not endpoint_free(endpoint)


def study(task: str, cfg: Config, out: Path, labeler: str, n_pairs: int | None, batch: int, timeout_s: float,
          alive=lambda: True) -> dict:
    folder = out / task
    folder.mkdir(parents=True, exist_ok=True)
    cache = folder / "images.npz"
    if cache.exists() and np.load(cache)["images"].shape[1] == cfg.env.image_size:
        z = np.load(cache)
        s = StudySet(z["images"], z["truth"], z["episode"], z["step"], list(z["goal_steps"]))
    else:
        t0 = time.monotonic()
        s = study_set(task, cfg.env.image_size, seed=cfg.run.seed)
        np.savez_compressed(cache, images=s.images, truth=s.truth, episode=s.episode, step=s.step,
                            goal_steps=np.asarray(s.goal_steps))
        print(f"  {task}: {len(s.images)} expert images rendered in {time.monotonic() - t0:.1f}s "
              f"(goal at steps {s.goal_steps})", flush=True)
    pairs = ordered_pairs(len(s.images))
    if n_pairs is not None and n_pairs < len(pairs):
        pairs = pairs[np.sort(np.random.default_rng(0).permutation(len(pairs))[:n_pairs])]
    answers_path = folder / "answers.csv"
    done = load_answers(answers_path)
    todo = np.array([p for p in pairs if (int(p[0]), int(p[1])) not in done], dtype=int).reshape(-1, 2)
    print(f"  {task}: {len(pairs):,} pairs, {len(pairs) - len(todo):,} answered already, {len(todo):,} to ask", flush=True)
    t0 = time.monotonic()
    if len(todo):
        query(cfg, task, s, todo, answers_path, batch, labeler, timeout_s, alive)
    wall = time.monotonic() - t0
    done = load_answers(answers_path)
    labels = np.array([done[(int(i), int(j))][0] for i, j in pairs])
    parsed = np.array([done[(int(i), int(j))][1] for i, j in pairs])
    texts = [done[(int(i), int(j))][2] for i, j in pairs]
    truth = ground_truth(s.truth, pairs, cfg.labeler.same_state)
    backend = cfg.labeler.backend + (f" ({cfg.labeler.model})" if cfg.labeler.backend != "oracle" else
                                     f" (profile {cfg.labeler.profile})" if cfg.labeler.profile != "none" else
                                     f" (a = {cfg.labeler.accuracy:g})")
    stats = write_task(folder, task, s, pairs, truth, labels, parsed, texts, backend)
    stats["wall_s"] = wall
    print(f"  {task}: accuracy {_fmt('accuracy', stats['accuracy'])}, image 2 {int(stats['prefers_image_2']):,}, "
          f"no preference {int(stats['no_preference']):,}; {len(todo):,} pairs asked in {wall:.1f}s → {folder / 'report.md'}",
          flush=True)
    return stats


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m experiments.label_study", description=__doc__.split("\n\n")[0],
                                 epilog="Overrides (a.b=c) configure the labeler and the images, e.g. "
                                        "labeler.backend=openai labeler.base_url=... env.image_size=300")
    ap.add_argument("--task", default="button-press", help=f"a task, or 'all' ({', '.join(TASKS)})")
    ap.add_argument("--profile", default=None, help="config profile (default: the machine's, as `make up`)")
    ap.add_argument("--out", type=Path, default=ROOT / "runs" / "label-study")
    ap.add_argument("--pairs", type=int, default=None, help="ask only this many of the 10,000 (a fixed random subset)")
    ap.add_argument("--batch", type=int, default=100, help="pairs per label query")
    ap.add_argument("--connect", default=None, help="a running labeler's router endpoint (else one is started here)")
    ap.add_argument("--labeler", default=LABELER_NAME, help="the labeler's name with --connect")
    ap.add_argument("--timeout-s", type=float, default=3600.0, help="longest wait for one query's answer")
    ap.add_argument("overrides", nargs="*")
    args = ap.parse_args(argv)
    tasks = list(TASKS) if args.task == "all" else [args.task]
    profile = resolve_profile(args.profile)
    try:
        for t in tasks:
            task_spec(t)
        cfgs = {t: load_config(profile, overrides=[*args.overrides, f"env.task={t}"]) for t in tasks}
    except (ConfigError, ValueError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    if args.pairs is not None and args.pairs < 1:
        print("error: --pairs must be at least 1", file=sys.stderr)
        return 2
    args.out.mkdir(parents=True, exist_ok=True)
    labeler_proc = None
    try:
        for cfg in cfgs.values():      # a labeler started here: the study's own credentials; --connect: the checkout's
            if args.connect:
                cfg.zenoh.connect, cfg.zenoh.start_router = [args.connect], False
            line = credentials.default_login(cfg.zenoh, cfg.run.runs_dir if args.connect else args.out,
                                             starts_router=not args.connect)
            if line and cfg is cfgs[tasks[0]]:
                print(line, file=sys.stderr if line.startswith("not authenticated") else sys.stdout, flush=True)
        if not args.connect:
            first = cfgs[tasks[0]]
            labeler_proc = start_labeler(first, profile, [*args.overrides, f"env.task={tasks[0]}"],
                                         args.out / "labeler.log")
            if not _listening(labeler_proc, first.zenoh.connect[0], first.zenoh.router_timeout_s):
                lines = (args.out / "labeler.log").read_text(errors="replace").strip().splitlines()[-3:]
                print(f"error: the labeler exited (code {labeler_proc.poll()}) before it listened: "
                      + " | ".join(lines), file=sys.stderr)
                return 2 if labeler_proc.poll() == 2 else 1
            for cfg in cfgs.values():
                cfg.zenoh.connect = first.zenoh.connect
            print(f"labeler ({first.labeler.backend}) on {first.zenoh.connect[0]}, log {args.out / 'labeler.log'}",
                  flush=True)
        for t in tasks:
            if labeler_proc is not None and labeler_proc.poll() is not None:
                print(f"error: the labeler exited with code {labeler_proc.returncode}; see {args.out / 'labeler.log'}",
                      file=sys.stderr)
                return 1
            study(t, cfgs[t], args.out, args.labeler if args.connect else LABELER_NAME, args.pairs, args.batch,
                  args.timeout_s, alive=lambda: labeler_proc is None or labeler_proc.poll() is None)
    except KeyboardInterrupt:
        print("interrupted: the answers so far are kept; the same command continues", file=sys.stderr)
        return 130
    except ServiceFailure as e:          # e.g. no router at --connect
        print(f"error: {e}; the answers so far are kept", file=sys.stderr)
        return 1
    except SystemExit as e:              # the labeler ended mid-study: its own last words
        print(e, file=sys.stderr)
        if labeler_proc is not None and (args.out / "labeler.log").exists():
            tail = (args.out / "labeler.log").read_text(errors="replace").strip().splitlines()[-2:]
            print("  the labeler's log ends: " + " | ".join(tail), file=sys.stderr)
        return 1
    finally:
        if labeler_proc is not None and labeler_proc.poll() is None:
            labeler_proc.terminate()
            try:
                labeler_proc.wait(30)
            except subprocess.TimeoutExpired:
                labeler_proc.kill()
    table = write_table(args.out)
    print(f"table of every task studied: {table}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
