"""report.html: what rollouts keep for it, the page and its folder (synthesised rows), its
size for the extended protocol's 250 rollouts, and the page in a real browser (Debian's
headless chromium through selenium; skipped where it is not installed)."""

import json
import shutil
from functools import cache

import cv2
import numpy as np
import pytest

from microhook.control import Controller
from microhook.evaluate.report_html import FILES, Evaluation, write_html_report
from microhook.evaluate.rollout import ATTENTION_SNAPSHOTS, RolloutConfig, rollout
from microhook.evaluate.runner import THUMBNAIL_PX, protocol_jobs
from microhook.evaluate.video import jpeg_base64
from microhook.policy.inference import PolicyOutput
from microhook.sim.env import HookingEnv

OUTCOMES = ["success", "fme_pushed", "missed_loop", "success", "time_limit"]


@cache
def scene_frame(setup: str) -> np.ndarray:
    """A real first frame of ``setup`` (stills of real frames compress as real ones do)."""
    image, _ = HookingEnv(setup).reset(seed=100_000)
    return image


def synthetic_row(index: int, setup: str, rng: np.random.Generator, cycles: int = 400) -> dict:
    """A rollout row as ``runner.rollout_row`` writes it, of ``cycles`` cycles (400: the
    time limit, the longest), with attention; the trajectory jitters (harder to compress
    than a real one's straight segments), the stills are real frames of the setup."""
    outcome = OUTCOMES[index % len(OUTCOMES)]
    tip = np.cumsum(rng.normal(0.0, 4.0, (cycles + 1, 3)), axis=0) + np.array(
        [-150.0, -10.0, -700.0]
    )
    loop = np.zeros((cycles + 1, 3)) + rng.normal(0.0, 0.5, (cycles + 1, 3))
    frame = scene_frame(setup)
    small = cv2.resize(frame, (128, 128), interpolation=cv2.INTER_AREA)
    shots = [
        {
            "cycle": c,
            "frame_jpeg": jpeg_base64(small),
            "map": np.round(rng.random((16, 16)), 2).tolist(),
        }
        for c in np.linspace(0, cycles - 2, ATTENTION_SNAPSHOTS).astype(int).tolist()
    ]
    return {
        "setup": setup,
        "seed": 100_000 + index,
        "outcome": outcome,
        "success": outcome == "success",
        "cycles": cycles,
        "time_s": cycles * 0.15,
        "positions_C": tip.tolist(),
        "progress": rng.normal(size=cycles // 2).tolist(),
        "w_local": rng.random(cycles // 2).tolist(),
        "loop_C": np.round(loop, 3).tolist(),
        "rim_contact_cycle": cycles // 2 if index % 3 else None,
        "threading_cycle": cycles // 2 + 2 if index % 3 else None,
        "thumbnail_jpeg": jpeg_base64(frame, THUMBNAIL_PX),
        "attention": shots,
    }


def synthetic_rows(protocol: str, per_setup: int | None = None, cycles: int = 400) -> list[dict]:
    rng = np.random.default_rng(0)
    jobs = protocol_jobs(protocol, per_setup)
    return [synthetic_row(i, setup, rng, cycles) for i, (setup, _) in enumerate(jobs)]


@pytest.fixture(scope="module")
def page(tmp_path_factory):
    """A page of two methods: MicroHookACT (paper's row beside it) and the expert."""
    out = tmp_path_factory.mktemp("report")
    ours = synthetic_rows("paper", per_setup=2, cycles=60)
    expert = synthetic_rows("paper", per_setup=1, cycles=60)
    for row in expert:
        del row["attention"]  # the expert has no attention to show
    evaluations = [
        Evaluation("microhookact", "paper", ours, "ours.json"),
        Evaluation("expert", "paper", expert, "expert.json"),
    ]
    return write_html_report(out, evaluations, "two methods"), len(ours) + len(expert)


def test_the_page_has_table_one_beside_the_paper_and_a_row_per_rollout(page):
    path, count = page
    html = path.read_text()
    assert "Ours (MicroHookACT) (measured)" in html and "Ours (MicroHookACT) (paper)" in html
    assert "29/30" in html  # the paper's overall
    assert "[0." in html  # Wilson intervals
    assert html.count('<tr class="rollout"') == count
    assert html.count('loading="lazy"') == count
    # Self-contained: nothing is fetched from the network, and every file it names exists.
    assert "http://" not in html and "https://" not in html
    files = path.parent / FILES
    for kind, expected in (("thumbs", count), ("plots", count), ("attention", 10)):
        assert len(list((files / kind).iterdir())) == expected
    for name in ("thumbs", "plots", "attention"):
        for f in (files / name).iterdir():
            assert f"{FILES}/{name}/{f.name}" in html


def test_a_rerun_replaces_the_page_folder_whole(tmp_path):
    rows = synthetic_rows("paper", per_setup=1, cycles=20)
    write_html_report(tmp_path, [Evaluation("expert", "paper", rows, "a.json")], "a")
    write_html_report(tmp_path, [Evaluation("expert", "paper", rows[:2], "b.json")], "b")
    assert len(list((tmp_path / FILES / "plots").iterdir())) == 2
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted([FILES, "report.html"])


@pytest.mark.parametrize(
    ("change", "message"),
    [
        (lambda r: r.pop("cycles"), "rollout 1: field 'cycles' is missing"),
        (lambda r: r.update(seed="x"), "rollout 1: field 'seed': expected int"),
        (lambda r: r.update(positions_C=[[1.0, 2.0]]), "field 'positions_C': expected finite"),
        (lambda r: r.update(threading_cycle=999), "field 'threading_cycle': expected null or"),
        (lambda r: r.update(thumbnail_jpeg="bm90IGEganBlZw=="), "field 'thumbnail_jpeg'"),
    ],
)
def test_a_bad_row_is_refused_naming_file_rollout_and_field(tmp_path, change, message):
    rows = synthetic_rows("paper", per_setup=1, cycles=10)[:2]
    change(rows[1])
    with pytest.raises(ValueError, match=r"rows\.json: rollout 1") as err:
        write_html_report(tmp_path, [Evaluation("expert", "paper", rows, "rows.json")], "t")
    assert message in str(err.value)
    assert not (tmp_path / "report.html").exists()


def test_rows_of_older_files_without_the_new_fields_still_show(tmp_path):
    rows = synthetic_rows("paper", per_setup=1, cycles=10)
    for row in rows:
        for name in ("loop_C", "rim_contact_cycle", "threading_cycle", "thumbnail_jpeg"):
            del row[name]
        del row["attention"]
    path = write_html_report(tmp_path, [Evaluation("hlf", "paper", rows, "old.json")], "old")
    assert path.read_text().count('<tr class="rollout"') == len(rows)


class _Attending(Controller):
    """Moves down C-Z with an attention map and a progress that turns positive on call 10."""

    def __init__(self) -> None:
        super().__init__(2)
        self.calls = 0

    def predict_action_chunks(self, observations, rollouts):
        self.calls += 1
        chunk = np.array([[0.0, 0.0, 5.0], [0.0, 0.0, 10.0]])
        attention = np.full((8, 8), self.calls / 100.0)
        return [PolicyOutput(chunk, attention=attention, progress=self.calls - 10.0, w_local=0.5)]


def test_a_rollout_keeps_a_few_attention_maps_spread_over_it_and_the_switch_to_threading():
    result = rollout(_Attending(), "standard", 100_000, RolloutConfig(max_cycles=60))
    assert result.cycles == 60
    shots = result.attention
    assert len(shots) == ATTENTION_SNAPSHOTS
    assert shots[0].cycle == 0 and shots[-1].cycle >= 40  # spread to the end, not the start
    assert shots[0].frame.shape == (128, 128, 3) and shots[0].attention.shape == (8, 8)
    assert result.threading_cycle == 18  # call 10 (progress 0) saw the frame of cycle 18
    assert result.last_frame.shape == (384, 384, 3)
    assert result.loop_C.shape == result.positions_C.shape
    assert len(result.contact) == 61 and len(result.commands_C) == 60


@pytest.mark.slow  # 21 s on the shared 2-core machine: five expert rollouts
def test_evaluate_writes_the_page_with_thumbnails_threading_and_rim_contact(tmp_path):
    """The scripted expert hooks Standard's first seed in about 100 cycles."""
    from microhook.cli import main

    out = tmp_path / "eval"
    args = ["evaluate", "expert", "--per-setup", "1", "--max-cycles", "130", "--workers", "1"]
    assert main([*args, "--video", "--out", str(out)]) == 0
    rows = json.loads((out / "rollouts.json").read_text())
    hooked = [r for r in rows if r["success"]]
    assert hooked
    for row in hooked:
        assert 0 < row["rim_contact_cycle"] <= row["threading_cycle"] < row["cycles"]
    html = (out / "report.html").read_text()
    assert html.count('<tr class="rollout"') == len(rows)
    assert f'data-src="videos/{rows[0]["video"]}"' in html
    assert len(list((out / FILES / "thumbs").iterdir())) == len(rows)
    assert json.loads((out / "summary.json").read_text())["max_cycles"] == 130


def test_the_folder_of_250_rollouts_of_400_cycles_stays_under_50_mb(tmp_path):
    """Every file grows by rollout, so 25 rollouts' folder (rollouts.json included) times
    10 stands for the extended protocol's 250 (docs/evaluation.md measured the 250)."""
    rows = synthetic_rows("extended")[::10]
    assert len(rows) == 25
    (tmp_path / "rollouts.json").write_text(json.dumps(rows, indent=2))
    write_html_report(tmp_path, [Evaluation("microhookact", "extended", rows, "r.json")], "25")
    size = sum(f.stat().st_size for f in tmp_path.rglob("*") if f.is_file())
    assert 10 * size < 50e6


def _browser():
    """A headless chromium driven by selenium, or a skip saying what is missing."""
    webdriver = pytest.importorskip("selenium.webdriver", reason="selenium is not installed")
    for program in ("chromium", "chromedriver"):
        if shutil.which(program) is None:
            pytest.skip(
                f"{program} not found: install Debian's chromium and chromium-driver "
                "(apt-get install chromium chromium-driver; .ci/run does)"
            )
    options = webdriver.ChromeOptions()
    options.binary_location = shutil.which("chromium")
    for flag in (
        "--headless=new", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
        "--disable-background-networking", "--disable-component-update", "--disable-sync",
        "--window-size=1300,1100",
    ):  # fmt: skip
        options.add_argument(flag)
    # The driver Debian ships: selenium must not look for (or download) another.
    service = webdriver.ChromeService(executable_path=shutil.which("chromedriver"))
    return webdriver.Chrome(options=options, service=service)


def test_the_page_works_in_a_real_browser(page, tmp_path_factory):
    from selenium.webdriver.common.by import By
    from selenium.webdriver.support.select import Select
    from selenium.webdriver.support.wait import WebDriverWait

    path, count = page
    browser = _browser()
    try:
        browser.get(path.as_uri())
        rows = browser.find_elements(By.CSS_SELECTOR, "tr.rollout")
        assert len(rows) == count and all(row.is_displayed() for row in rows)
        assert len(browser.find_elements(By.CSS_SELECTOR, "table.table-one tbody tr")) == 3

        Select(browser.find_element(By.CSS_SELECTOR, "select[name=setup]")).select_by_visible_text(
            "Standard"
        )
        shown = [row for row in rows if row.is_displayed()]
        assert len(shown) == 3  # two of ours, one of the expert's
        assert browser.find_element(By.ID, "shown").text == "3"
        Select(browser.find_element(By.CSS_SELECTOR, "select[name=cause]")).select_by_visible_text(
            "fme_pushed"
        )
        assert [row.get_attribute("data-cause") for row in rows if row.is_displayed()] == [
            "fme_pushed"
        ]
        Select(browser.find_element(By.CSS_SELECTOR, "select[name=cause]")).select_by_index(0)

        seed = browser.find_element(By.XPATH, "//table[@id='rollouts']//th[text()='seed']")
        seed.click()
        seed.click()  # descending
        shown = browser.find_elements(By.CSS_SELECTOR, "tr.rollout")
        seeds = [int(r.find_elements(By.TAG_NAME, "td")[5].text) for r in shown if r.is_displayed()]
        assert seeds == sorted(seeds, reverse=True)

        first = next(r for r in shown if r.is_displayed())
        plot = browser.find_element(
            By.CSS_SELECTOR, f"#{first.get_attribute('id')}-detail img.plot"
        )
        assert not plot.is_displayed() and plot.get_attribute("src") in (None, "")
        first.click()
        WebDriverWait(browser, 10).until(
            lambda b: b.execute_script("return arguments[0].naturalWidth", plot) > 100
        )
        assert plot.is_displayed()
        shot = tmp_path_factory.mktemp("screenshot") / "report.png"
        browser.save_screenshot(str(shot))
        assert shot.stat().st_size > 10_000
        print(f"screenshot of the page: {shot}")
    finally:
        browser.quit()
