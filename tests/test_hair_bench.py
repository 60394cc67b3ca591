"""The strand benchmark runs end to end on a tiny size and prints its table (not a timing test)."""

import importlib.util


def test01_bench_strands_tiny(repo_root, capsys, tmp_path):
    spec = importlib.util.spec_from_file_location("bench_strands", repo_root / "scripts/bench_strands.py")
    bench = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(bench)
    assert bench.main(["--sizes", "300", "--frames", "3", "--plot", str(tmp_path / "b.png"),
                       "--sweep-points", "4", "16"]) == 0
    out = capsys.readouterr().out
    header = next(line for line in out.splitlines() if line.split()[:2] == ["strands", "segments"])
    row = out.splitlines()[out.splitlines().index(header) + 1].split()
    assert int(row[0]) == 300 - 1 and int(row[1]) == 299 * 15     # one degenerate strand cleaned
    assert float(row[-2]) < 1e-6 and float(row[-1]) < 1e-4       # Dr.Jit matches NumPy
    assert (tmp_path / "b.png").stat().st_size > 1000
    lines = out.splitlines()
    head = next(i for i, x in enumerate(lines) if x.split()[:2] == ["points", "gaussians"])
    sweep = [line.split() for line in lines[head + 1:] if line.split()[:1] and line.split()[0].isdigit()]
    assert [int(r[0]) for r in sweep] == [4, 16]
    assert float(sweep[1][2]) < 0.5 * float(sweep[0][2])         # more points, less shape error
