"""Run in slicer-core's own venv (:mod:`slicer_env`): 3D Slicer's storage nodes read and write
the files a test names. Jobs come as a JSON list on stdin; results go out as one JSON line.

Uses Slicer's classes only (``vtkMRMLLinearTransformSequenceStorageNode``,
``vtkMRMLMarkupsJsonStorageNode``, ``vtkMRMLMarkupsFiducialStorageNode``), nothing of the
product's: what Slicer makes of a file is Slicer's own answer.
"""

from __future__ import annotations

import json
import sys

import slicer
import vtk


def new_scene():
    return slicer.vtkMRMLScene()  # slicer-core registers the markups and sequence classes


def read_sequence(scene, path: str):
    """The first transform sequence Slicer's reader makes of the file (its Sequences module
    names it by the transform; one sequence per storage node)."""
    seq = slicer.vtkMRMLSequenceNode()
    scene.AddNode(seq)
    storage = slicer.vtkMRMLLinearTransformSequenceStorageNode()
    scene.AddNode(storage)
    storage.SetFileName(path)
    ok = bool(storage.ReadData(seq))
    return ok, seq


def job_read_sequence(job: dict) -> dict:
    ok, seq = read_sequence(new_scene(), job["path"])
    matrices, index = [], []
    m = vtk.vtkMatrix4x4()
    for i in range(seq.GetNumberOfDataNodes()):
        seq.GetNthDataNode(i).GetMatrixTransformToParent(m)
        matrices.append([m.GetElement(r, c) for r in range(4) for c in range(4)])
        index.append(seq.GetNthIndexValue(i))
    return {
        "ok": ok,
        "source": seq.GetAttribute("Sequences.Source"),
        "index_name": seq.GetIndexName(),
        "n": seq.GetNumberOfDataNodes(),
        "index": index,
        "matrices": matrices,
    }


def job_write_sequence(job: dict) -> dict:
    scene = new_scene()
    ok, seq = read_sequence(scene, job["path"])
    storage = slicer.vtkMRMLLinearTransformSequenceStorageNode()
    scene.AddNode(storage)
    storage.SetFileName(job["out"])
    return {"ok": ok and bool(storage.WriteData(seq))}


def job_read_markups(job: dict) -> dict:
    scene = new_scene()
    storage = slicer.vtkMRMLMarkupsJsonStorageNode()
    scene.AddNode(storage)
    types: list[str] = []  # std::vector<std::string>&: the wrapping fills a list
    storage.GetMarkupsTypesInFile(job["path"], types)
    out = []
    for k in range(len(types)):
        node = storage.AddNewMarkupsNodeFromFile(job["path"], "", k)
        if node is None:
            out.append(None)
            continue
        points = []
        for i in range(node.GetNumberOfControlPoints()):
            ras = [0.0, 0.0, 0.0]
            node.GetNthControlPointPosition(i, ras)
            points.append({"label": node.GetNthControlPointLabel(i), "ras": ras})
        out.append({"class": node.GetClassName(), "name": node.GetName(), "points": points})
    return {"types": list(types), "nodes": out}


def job_write_points(job: dict) -> dict:
    """A point list placed in Slicer (RAS, as Slicer's world is), saved by Slicer's writers."""
    scene = new_scene()
    node = slicer.vtkMRMLMarkupsFiducialNode()
    scene.AddNode(node)
    for label, ras in job["points"].items():
        node.AddControlPoint(ras, label)
    written = {}
    for key, cls in (
        ("json", slicer.vtkMRMLMarkupsJsonStorageNode),
        ("fcsv", slicer.vtkMRMLMarkupsFiducialStorageNode),
    ):
        if key in job:
            storage = cls()
            scene.AddNode(storage)
            storage.SetFileName(job[key])
            written[key] = bool(storage.WriteData(node))
    return written


def main() -> None:
    jobs = json.loads(sys.stdin.read())
    results = [globals()[f"job_{job['op']}"](job) for job in jobs]
    sys.stdout.write("\n" + json.dumps(results) + "\n")


if __name__ == "__main__":
    main()
