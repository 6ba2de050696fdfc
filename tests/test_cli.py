"""The kfalign command line: simulate -> fit round trip, summaries, errors."""
import numpy as np
import pyarrow.parquet as pq

from kfalign.cli import main


def test_simulate_then_fit(tmp_path, capsys):
    out = tmp_path / "run"
    assert main(["simulate", "--detector", "velo", "--tracks", "300", "--seed", "2", "--out", str(out)]) == 0
    assert (out / "geometry.yaml").exists() and (out / "hits.parquet").exists()
    assert main(["fit", "--geometry", str(out / "geometry.yaml"), "--hits", str(out / "hits.parquet"),
                 "--out", str(out / "fit"), "--threads", "2"]) == 0
    text = capsys.readouterr().out
    assert "fitted:" in text and "mean chi2/ndf" in text
    assert "pull rms (radial)" in text and "pull rms (azimuthal)" in text
    tracks = pq.read_table(out / "fit" / "tracks.parquet").to_pydict()
    res = pq.read_table(out / "fit" / "residuals.parquet").to_pydict()
    assert set(tracks) >= {"event", "track", "chi2", "ndf", "status", "x", "y", "tx", "ty", "err_x"}
    assert set(res) == {"event", "track", "module", "res_u", "res_v", "pull_u", "pull_v"}
    assert all(s == "ok" for s in tracks["status"])
    # R and phi sensors measure one coordinate: v is NaN
    assert np.all(np.isnan(np.array(res["res_v"], float)))
    assert np.isfinite(np.array(res["pull_u"], float)).all()


def test_fit_reports_bad_geometry(tmp_path, capsys):
    g = tmp_path / "g.yaml"
    g.write_text("modules: [ {id: 0, position: [0, 0]\n")
    h = tmp_path / "h.parquet"
    assert main(["fit", "--geometry", str(g), "--hits", str(h), "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err
    assert "g.yaml" in err and "malformed YAML" in err


def test_fit_strict_stops_at_bad_row(tmp_path, capsys):
    out = tmp_path / "run"
    main(["simulate", "--detector", "telescope", "--tracks", "20", "--out", str(out)])
    t = pq.read_table(out / "hits.parquet")
    u = np.array(t.column("u")).copy()
    u[5] = np.nan
    import pyarrow as pa
    t = t.set_column(t.schema.get_field_index("u"), "u", pa.array(u))
    pq.write_table(t, out / "bad.parquet")
    args = ["fit", "--geometry", str(out / "geometry.yaml"), "--hits", str(out / "bad.parquet"), "--out", str(tmp_path / "o")]
    assert main(args + ["--strict"]) == 2
    assert "bad.parquet: row 5" in capsys.readouterr().err
    # without --strict the track fails with its reason and the others are fitted
    assert main(args) == 0
    cap = capsys.readouterr()
    assert "failed: 1" in cap.out and "row 5" in cap.err
