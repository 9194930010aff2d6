"""The dashboard in a real browser: Playwright driving Debian's headless chromium."""

import os
import subprocess
import sys
from dataclasses import replace
from pathlib import Path

import pytest

from e4p.client import Client
from e4p.data import write_lerobot, write_parquet

from ..helpers import ADMIN, NGINX, ROOT, Nginx, Service, cancel_the_probe, gaussian_frames, wait_until

CHROMIUM = "/usr/bin/chromium"
ARTIFACTS = ROOT / "tests" / "artifacts"

sync_api = pytest.importorskip("playwright.sync_api")
if not Path(CHROMIUM).exists():
    pytest.skip("Debian's chromium is not installed (.ci/run installs it)", allow_module_level=True)


@pytest.fixture
def browser():
    with sync_api.sync_playwright() as pw:
        b = pw.chromium.launch(executable_path=CHROMIUM, headless=True,
                               args=["--no-sandbox", "--disable-gpu", "--disable-background-networking"])
        yield b
        b.close()


@pytest.fixture
def page(browser, request):
    ctx = browser.new_context(viewport={"width": 1400, "height": 1800})
    pg = ctx.new_page()
    pg.errors = []  # what the browser's console would show a user as errors: failed loads, exceptions
    pg.on("console", lambda m: m.type == "error" and pg.errors.append(f"{m.text} ({m.location.get('url')})"))
    pg.on("pageerror", lambda e: pg.errors.append(str(e)))
    yield pg
    if getattr(request.node, "rep_call", None) is not None and request.node.rep_call.failed:
        ARTIFACTS.mkdir(parents=True, exist_ok=True)
        pg.screenshot(path=str(ARTIFACTS / f"{request.node.name}.png"), full_page=True)
    ctx.close()


@pytest.fixture
def diagnosed(service, tmp_path):
    """A project whose pt and pm datasets have been uploaded and diagnosed."""
    service.start_server(workers=1)
    c = Client(service.url, ADMIN, state_dir=tmp_path / "state")
    c.create_project("atx", action_horizon=2)
    for src, scale, seed in (("pt", 0.5, 1), ("pm", 1.0, 2)):
        c.upload(write_parquet(gaussian_frames(40, 30, 2, scale, seed), tmp_path / f"{src}.parquet"), "atx", src)
        if src == "pt":
            cancel_the_probe(c, "atx")
    wait_until(lambda: c.boundaries("atx")["t_pm"], 240, "t_pm")
    yield service, c
    c.close()


def _login(page, url, key):
    page.goto(url + "/")
    page.fill("#key", key)
    page.click("#login button")


def _asked_over_a_poll(page) -> list[str]:
    """The addresses the page asks for over one poll's 2 s (and a half)."""
    asked = []
    page.on("request", asked.append)
    page.wait_for_timeout(2500)
    page.remove_listener("request", asked.append)
    return [r.url for r in asked]


def test_dashboard_shows_the_boundaries_and_curves_the_api_returns(diagnosed, page):
    svc, c = diagnosed
    _login(page, svc.url, ADMIN)
    b = c.boundaries("atx")
    page.wait_for_function("() => document.getElementById('t_pm-value').textContent !== '–'", timeout=15000)
    assert page.text_content("#t_pm-value") == f"{b['t_pm']['value']:.3f}"
    curve = c.curves("atx", "auc")
    points = page.evaluate("window.e4pCharts.auc.data.datasets[0].data")
    assert [p["x"] for p in points] == pytest.approx(curve["t"])
    assert [p["y"] for p in points] == pytest.approx(curve["auc"])
    marked = page.evaluate("window.e4pCharts.auc.data.datasets.find(d => d.label.startsWith('t_pm')).data[0].x")
    assert marked == pytest.approx(b["t_pm"]["value"])
    assert "pt" in page.text_content("#datasets") and "pm" in page.text_content("#datasets")
    assert "diagnose_pm" in page.text_content("#jobs")
    assert page.text_content("#workers") == "workers running: 1"
    assert page.text_content("#windows").startswith("pt: [0.000, 1.000]")
    # on a phone-sized screen the charts stack and wide tables scroll in their box, not the page
    page.set_viewport_size({"width": 400, "height": 900})
    page.wait_for_timeout(300)
    assert page.evaluate("document.documentElement.scrollWidth") <= 400
    auc, rel = (page.locator("figure").nth(i).bounding_box() for i in (0, 1))
    assert rel["y"] >= auc["y"] + auc["height"] and auc["width"] > 300
    assert page.errors == []  # the page's own scripts, styles and charts run under its CSP
    # a script injected into the page (what an XSS would do to read the key) does not run
    page.evaluate("() => { const s = document.createElement('script'); s.textContent = 'window.leaked = 1';"
                  " document.body.appendChild(s); }")
    assert page.evaluate("window.leaked") is None
    assert any("Content Security Policy" in e for e in page.errors)


def test_cancel_buttons_follow_the_keys_scope(diagnosed, page, browser):
    svc, c = diagnosed
    job = c.train("atx", "native", steps=100000)
    # a station's upload key: the page says what key it needs, and asks nothing it would be refused
    _login(page, svc.url, c.create_key("station", ["upload"], ["atx"])["key"])
    page.wait_for_selector("#error >> text=the dashboard reads, so it needs a key with the read scope", timeout=15000)
    assert _asked_over_a_poll(page) == [] and page.errors == [], page.errors
    reader = c.create_key("viewer", ["read"], ["atx"])["key"]
    _login(page, svc.url, reader)
    page.wait_for_selector("#jobs >> text=train", timeout=15000)
    assert page.locator("button.cancel").count() == 0  # a read-only key sees no cancel button
    # a key refused next: what the last one read goes from the page, and the page stops asking
    page.fill("#key", "e4p_not-a-key")
    page.click("#login button")
    page.wait_for_selector("#error >> text=401", timeout=15000)
    assert page.is_hidden("#project") and page.text_content("#projects") == "" == page.text_content("#whoami")
    assert _asked_over_a_poll(page) == []
    admin_page = browser.new_page()
    _login(admin_page, svc.url, ADMIN)
    admin_page.wait_for_selector(f"button.cancel[data-job='{job['id']}']", timeout=15000)
    admin_page.click(f"button.cancel[data-job='{job['id']}']")
    assert c.wait(job, timeout=30)["status"] == "cancelled"
    admin_page.close()


def test_the_loss_chart_shows_a_lone_validation_point_and_follows_the_chosen_project(diagnosed, page, tmp_path):
    svc, c = diagnosed
    c.create_project("bare", action_horizon=2, auto_diagnose=False)  # LeRobot data of task 3, no run
    c.upload(write_lerobot(gaussian_frames(4, 30, 2, 1.0, 3), tmp_path / "lerobot", task_id=3), "bare", "pt")
    run_id = c.wait(c.train("atx", "native", steps=60, log_every=20), timeout=120, check=True)["result"]["run_id"]
    val = [v for v in c.metrics(run_id)["val_loss"] if v is not None]
    assert len(val) == 1  # runs shorter than val_every are validated once, at the end
    page.goto(svc.url + "/#project=atx")
    page.fill("#key", ADMIN)
    page.click("#login button")
    page.wait_for_selector(f"#runs a[data-run='{run_id}']", timeout=15000)
    page.click(f"#runs a[data-run='{run_id}']")
    page.wait_for_function(f"() => document.getElementById('loss-caption').textContent === "
                           f"'Loss curve of run {run_id}'", timeout=15000)
    shown = page.evaluate("window.e4pCharts.loss.data.datasets[1].data")
    assert [p["y"] for p in shown] == pytest.approx(val)
    assert page.evaluate("window.e4pCharts.loss.getDatasetMeta(1).data[0].options.radius") > 0  # drawn, not a 0-px line
    # a loss within one decade is drawn on a linear axis, its labels apart: on a log axis Chart.js
    # stacked labels on each other (1.91, 1.93, 1.95 at the foot of a loss of 1.9-2.5)
    losses = [v for v in c.metrics(run_id)["loss"] + val if v is not None]
    assert max(losses) / min(losses) < 10
    assert page.evaluate("window.e4pCharts.loss.options.scales.y.type") == "linear"
    gaps = page.evaluate("""() => { const y = window.e4pCharts.loss.scales.y;
        const px = y.ticks.filter((t) => t.label !== '').map((t) => y.getPixelForValue(t.value));
        return px.slice(1).map((p, i) => Math.abs(p - px[i])); }""")
    assert len(gaps) >= 2 and min(gaps) >= 12, gaps
    # a run that held nothing out has no validation curve, so no legend entry for one; and a run no
    # longer than log_every has one train loss, at its last step, drawn as a point too
    bare_run = c.wait(c.train("atx", "native", steps=10, log_every=20, val_fraction=0), timeout=120,
                      check=True)["result"]["run_id"]
    page.reload()
    page.wait_for_selector(f"#runs a[data-run='{bare_run}']", timeout=15000)
    page.click(f"#runs a[data-run='{bare_run}']")
    page.wait_for_function(f"() => document.getElementById('loss-caption').textContent === "
                           f"'Loss curve of run {bare_run}'", timeout=15000)
    assert page.evaluate("window.e4pCharts.loss.data.datasets.map(d => d.label)") == ["train loss"]
    assert [p["x"] for p in page.evaluate("window.e4pCharts.loss.data.datasets[0].data")] == [10]
    assert page.evaluate("window.e4pCharts.loss.getDatasetMeta(0).data[0].options.radius") > 0
    # the pt-only policy that diagnose_tm trains is listed as its probe, not as one more native run
    probe = c.wait(c.diagnose("atx", "tm", train_steps=20, n_chunks=32, n_bootstrap=10), timeout=120,
                   check=True)["result"]["run_id"]
    page.reload()
    page.wait_for_selector(f"#runs a[data-run='{probe}']", timeout=15000)
    cells = {r: page.text_content(f"#runs tr:has(a[data-run='{r}']) td:nth-child(3)") for r in (probe, bare_run)}
    assert cells == {probe: "native (t_tm probe)", bare_run: "native"}
    # the chosen run deleted while the page is open: the chart falls back to the newest run, and no
    # error (its curve, asked for on every refresh, would be a 404)
    page.click(f"#runs a[data-run='{bare_run}']")
    page.wait_for_function(f"() => document.getElementById('loss-caption').textContent === "
                           f"'Loss curve of run {bare_run}'", timeout=15000)
    c.delete_run(bare_run)
    page.wait_for_function(f"() => document.getElementById('loss-caption').textContent === "
                           f"'Loss curve of run {probe}'", timeout=15000)
    page.wait_for_timeout(2500)  # one more refresh
    assert page.is_hidden("#error") and page.locator(f"#runs a[data-run='{bare_run}']").count() == 0
    # a link to another project pasted into the open page: only its hash changes
    page.evaluate("location.hash = '#project=bare'")
    page.wait_for_function("() => document.getElementById('project-name').textContent === 'bare'", timeout=15000)
    page.wait_for_function("() => document.getElementById('loss-caption').textContent === 'Loss curve (no run yet)'",
                           timeout=15000)
    assert page.evaluate("window.e4pCharts.loss.data.datasets.length") == 0  # not atx's run any more
    row = page.locator("#datasets tr").nth(1).locator("td").all_text_contents()
    header = page.locator("#datasets tr").first.locator("th").all_text_contents()
    assert dict(zip(header, row))["task"] == "3 insert the peg"  # the number, with LeRobot's name for it


def test_queued_jobs_with_no_worker_a_boundarys_warnings_and_a_datasets_notes_say_so(service, page, tmp_path):
    service.start_server(workers=0)
    with Client(service.url, ADMIN, state_dir=tmp_path / "state") as c:
        c.create_project("atx", action_horizon=4, auto_diagnose=False)
        c.submit("atx", "sleep", {"seconds": 1})
        short = c.upload(write_parquet(gaussian_frames(4, 5, 2, 1.0, 1), tmp_path / "short.parquet"), "atx", "pt")
        [note] = short["stats"]["notes"]  # 5-frame episodes, chunks of 4: 3 of each 5 chunks padded
        assert note.startswith("60% of this dataset's action chunks run past their episode's end")
        # reliance curves measured elsewhere that never cross: t_tm = 0, with the reason
        t_tm = c.post_reliance_curves("atx", [0, 0.5, 1], [0.1, 0.1, 0.1], [1, 1, 1], source="pi05 probe")["t_tm"]
        [warning] = t_tm["warnings"]
        _login(page, service.url, ADMIN)
        page.wait_for_selector("#jobs >> text=sleep", timeout=15000)
        assert page.text_content("#workers") == ("no worker is running: the queued jobs wait until one starts "
                                                 "(e4p worker)")
        assert page.text_content("#t_tm-meta .warning") == f"⚠ {warning}"
        # where it came from, with no interval it was not sent (it read "[–, –] · job external")
        assert page.text_content("#t_tm-meta") == f"pi05 probe⚠ {warning}"
        assert page.text_content("#datasets .warning") == f"⚠ {note}"
        r = subprocess.run([sys.executable, "-m", "app.cli", "boundaries", "atx"], capture_output=True, text=True,
                           cwd=ROOT, env={**os.environ, "E4P_URL": service.url, "E4P_API_KEY": ADMIN})
        assert r.returncode == 0 and f"warning: t_tm: {warning}" in r.stdout, r.stdout + r.stderr
        # nothing went wrong, t_pm's curve not asked for either (a 404 the browser reported on each refresh)
        assert page.errors == []
    # the server restarted under the open page: the error it showed meanwhile goes once it answers
    service.server.stop()
    page.wait_for_selector("#error", state="visible", timeout=15000)
    service.start_server(workers=0)
    page.wait_for_selector("#error", state="hidden", timeout=15000)
    assert page.text_content("#jobs").count("sleep") == 1
    # a key given while the server is away is given again until it answers
    service.server.stop()
    page.click("#login button")
    page.wait_for_selector("#error", state="visible", timeout=15000)
    page.evaluate("document.getElementById('jobs').innerHTML = ''")  # what the key's start draws again
    service.start_server(workers=0)
    page.wait_for_selector("#jobs >> text=sleep", timeout=15000)
    assert page.is_hidden("#error")


def test_a_missing_boundary_and_an_empty_project_say_what_is_on_its_way_or_what_to_do(service, page, tmp_path):
    # a card said "not diagnosed yet" whether its diagnosis was queued, had failed or never ran, and a
    # new project's tables were bare headers
    service.start_server(workers=0)
    with Client(service.url, ADMIN, state_dir=tmp_path / "state") as c:
        c.create_project("mm", action_horizon=2, auto_diagnose=False)
        c.create_project("new", action_horizon=2)
        c.upload(write_parquet(gaussian_frames(12, 30, 2, 1.0, 1), tmp_path / "pt.parquet"), "mm", "pt")
        _login(page, service.url, ADMIN)
        page.click("#projects >> text=mm")
        page.wait_for_selector("#t_pm-meta >> text=e4p diagnose mm pm", timeout=15000)
        assert page.text_content("#t_pm-meta") == "not diagnosed yet: e4p diagnose mm pm (it needs pt and pm datasets)"
        assert page.text_content("#t_tm-meta") == "not diagnosed yet: e4p diagnose mm tm (it needs a pt dataset)"
        huge = gaussian_frames(12, 30, 2, 1.0, 2)  # pm at 1e20 pt's scale: the classifier overflows
        c.upload(write_parquet(replace(huge, actions=huge.actions * 1e20), tmp_path / "pm.parquet"), "mm", "pm")
        job = c.diagnose("mm", "pm", steps=50, n_bootstrap=10)
        page.wait_for_selector(f"#t_pm-meta >> text=diagnose_pm job {job['id']} is queued", timeout=15000)
        service.start_worker()
        failed = c.wait(job, timeout=120)
        assert failed["status"] == "failed"
        page.wait_for_selector("#t_pm-meta .warning", timeout=15000)
        assert page.text_content("#t_pm-meta") == f"diagnose_pm job {job['id']} failed⚠ {failed['message']}"
        assert "overflow" in failed["message"]
        assert "no runs yet: e4p train mm queues one" in page.text_content("#runs")
        page.click("#projects >> text=new")
        page.wait_for_selector("#datasets >> text=no datasets yet", timeout=15000)
        assert page.text_content("#datasets td.empty") == ("no datasets yet: a station uploads one with "
                                                           "e4p upload new FILE --source pt")
        assert page.text_content("#jobs td.empty") == "no jobs yet"
        assert page.text_content("#history td.empty") == "no boundary computed yet"
        # and none of it in the console: no curve asked for where there is no boundary (a 404 each refresh)
        assert page.errors == []


def test_runs_datasets_and_a_stale_boundary_read_as_the_cli_gives_them(service, page, tmp_path):
    # a bare rate, "0.00" beside "0.01", claimed a difference that 200 episodes cannot resolve; the
    # CLI's `runs compare` gives successes/episodes and the interval, and so does the dashboard
    from app.db import get_database
    from app.models import Boundary, Project, Run

    service.start_server(workers=0)
    with Client(service.url, ADMIN, state_dir=tmp_path / "state") as c:
        c.create_project("mm", action_horizon=2, auto_diagnose=False)
        pt = c.upload(write_parquet(gaussian_frames(12, 30, 2, 1.0, 1), tmp_path / "pt.parquet"), "mm", "pt")
        c.upload(write_parquet(gaussian_frames(12, 30, 2, 1.0, 2), tmp_path / "pm.parquet"), "mm", "pm")
    ev = {"kind": "simulator", "task": "insert", "conditions": "full", "episodes": 200, "successes": 1,
          "success_rate": 0.005, "ci_low": 0.000884, "ci_high": 0.02779}
    # and an action error on the pt dataset the run trained on, which the comparison warns of
    offline = {"kind": "offline", "action_mse": 0.0123, "dataset_ids": [pt["id"]], "held_out": False, "steps": 10}
    with get_database(f"sqlite:///{service.data_dir / 'e4p.sqlite3'}").write() as s:
        pid = s.query(Project).filter_by(name="mm").one().id
        # and a stale boundary says what changed since, and what reads it again
        s.add(Boundary(project_id=pid, kind="t_pm", value=0.857673, ci_low=0.8, ci_high=0.9, settings={}, stale=True,
                       dataset_ids={"pt": [pt["id"]], "pm": [999]}))
        s.add(Run(project_id=pid, admission="e4p", windows={"pt": [0, 1], "pm": [0.857673, 1]},
                  pi={"pt": 0.5, "pm": 0.5}, dataset_ids={"pt": [pt["id"]]}, config={},
                  evaluation={"3": ev, "4": offline}))
    _login(page, service.url, ADMIN)
    page.click("#projects >> text=mm")
    page.wait_for_selector("#runs td >> text=e4p", timeout=15000)

    def rows(table):
        return page.eval_on_selector_all(f"#{table} tr", "rs => rs.map(r => [...r.children].map(c => c.textContent))")

    cells = rows("runs")
    run = dict(zip(cells[0], cells[1]))
    assert run["success"] == "1/200 [0.001, 0.028]", cells
    assert run["action MSE"] == "0.0123", cells
    assert page.text_content("#runs-warnings").startswith(
        f"⚠ run {run['run']}'s action error was scored on pt datasets it trained on ([{pt['id']}])")
    # windows and π as the CLI's tables give them, not as JSON
    assert (run["windows"], run["π"]) == ("pt=[0,1] pm=[0.858,1]", "pt=0.5 pm=0.5"), cells
    # the datasets in the order the method names the sources, pt first (alphabetical put pm there)
    assert [r[1] for r in rows("datasets")[1:]] == ["pt", "pm"]
    assert page.text_content("#t_pm-meta div.stale") == ("computed before pm dataset 999 was deleted; queue "
                                                         "diagnose_pm to read it again")


def test_the_api_docs_render_without_the_internet(service, page):
    # a lab's network often reaches nothing outside: every request off this machine fails here
    service.start_server(workers=0)
    offsite = []

    def only_local(route):
        if route.request.url.startswith(service.url):
            return route.continue_()
        if route.request.resource_type != "image":  # ReDoc's footer logo may be missing; nothing else
            offsite.append(route.request.url)
        return route.abort()

    page.route("**/*", only_local)
    page.goto(service.url + "/docs")
    page.wait_for_selector(".opblock-summary-path[data-path='/api/v1/projects/{project}/datasets']", timeout=20000)
    assert page.locator(".opblock").count() > 20 and offsite == []
    page.goto(service.url + "/redoc")
    page.wait_for_function("() => document.body.innerText.includes('Upload Dataset')", timeout=20000)
    assert offsite == []


@pytest.mark.skipif(NGINX is None, reason="nginx is not installed (.ci/run installs it)")
def test_the_dashboard_behind_a_proxy_that_serves_it_under_a_path(tmp_path, page):
    # its links and API calls went to the host's root: no style, no script, nothing shown
    svc = Service(tmp_path / "var", E4P_ROOT_PATH="/e4p")
    svc.start_server(workers=1)
    proxy = Nginx(tmp_path / "nginx", svc.port)
    try:
        with Client(proxy.url, ADMIN, state_dir=tmp_path / "state") as c:
            c.create_project("atx", action_horizon=2, auto_diagnose=False)
            c.upload(write_parquet(gaussian_frames(4, 30, 2, 1.0, 1), tmp_path / "pt.parquet"), "atx", "pt")
        _login(page, proxy.url, ADMIN)
        page.wait_for_selector("#datasets >> text=pt.parquet", timeout=15000)
        page.wait_for_selector("#workers >> text=workers running: 1", timeout=15000)  # /healthz's, under the path
        assert page.evaluate("getComputedStyle(document.querySelector('header')).display") == "flex"
        page.click("text=API docs")
        page.wait_for_selector(".opblock-summary-path[data-path='/api/v1/projects']", timeout=20000)
        assert page.url == proxy.url + "/docs"
        # the curves are not diagnosed (404); nothing else failed to load
        assert all("404" in e and "/e4p/api/v1/projects/atx/curves?kind=" in e for e in page.errors), page.errors
    finally:
        proxy.stop()
        svc.close()
