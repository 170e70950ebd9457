"""XDMF sidecar so ParaView (Xdmf reader) shows results snapshots as point data.

Each snapshot with a ``positions`` (N,3) [m] array becomes one time step of a
temporal collection: N vertices at the body positions (world frame, z up),
with every other numeric per-body array (first dimension N) as point data:
(N,) Scalar, (N,3) Vector, (N,6) Tensor6 (xx, xy, xz, yy, yz, zz), (N,9) or
(N,3,3) Tensor, other (N,k) a k-component Vector (e.g. quaternions; VTK keeps
the array but warns it cannot be the active vectors). Boolean and structured
arrays are left out. The HDF5 file is only referenced, never copied; call
after ``ResultsWriter.close()``. Checked with VTK's vtkXdmfReader (ParaView's
"XDMF Reader"): positions and point arrays read back equal.
"""

import os
import xml.etree.ElementTree as ET

import h5py

_NUMBER = {"f": "Float", "i": "Int", "u": "UInt"}
_BYTE_NUMBER = {"i": "Char", "u": "UChar"}


def _data_item(parent, ds, h5ref):
    kind, size = ds.dtype.kind, ds.dtype.itemsize
    number = _BYTE_NUMBER[kind] if size == 1 and kind in _BYTE_NUMBER else _NUMBER[kind]
    item = ET.SubElement(parent, "DataItem", Dimensions=" ".join(map(str, ds.shape)),
                         NumberType=number, Precision=str(size), Format="HDF")
    item.text = f"{h5ref}:{ds.name}"


def _attribute_type(shape):
    if len(shape) == 1:
        return "Scalar"
    if shape[1:] in ((3, 3), (9,)):
        return "Tensor"
    return "Tensor6" if shape[1:] == (6,) else "Vector"


def write_xdmf(h5path, xdmf_path=None):
    """Write ``<h5path stem>.xdmf`` (or ``xdmf_path``) next to the results; returns its path."""
    h5path = os.fspath(h5path)
    xdmf_path = os.fspath(xdmf_path or os.path.splitext(h5path)[0] + ".xdmf")
    h5ref = os.path.relpath(os.path.abspath(h5path), os.path.dirname(os.path.abspath(xdmf_path)))
    root = ET.Element("Xdmf", Version="3.0")
    series = ET.SubElement(ET.SubElement(root, "Domain"), "Grid", Name="snapshots",
                           GridType="Collection", CollectionType="Temporal")
    with h5py.File(h5path, "r") as f:
        groups = sorted(f.get("snapshots", {}).values(), key=lambda g: int(g.attrs["step"]))
        for group in groups:
            if "positions" not in group:
                continue
            n = group["positions"].shape[0]
            grid = ET.SubElement(series, "Grid", Name=f"step_{int(group.attrs['step'])}", GridType="Uniform")
            ET.SubElement(grid, "Time", Value=repr(float(group.attrs["time"])))
            ET.SubElement(grid, "Topology", TopologyType="Polyvertex", NumberOfElements=str(n),
                          NodesPerElement="1")
            _data_item(ET.SubElement(grid, "Geometry", GeometryType="XYZ"), group["positions"], h5ref)
            for name, ds in group.items():
                if name == "positions" or ds.ndim < 1 or ds.shape[0] != n or ds.dtype.kind not in _NUMBER:
                    continue
                attr = ET.SubElement(grid, "Attribute", Name=name, Center="Node",
                                     AttributeType=_attribute_type(ds.shape))
                _data_item(attr, ds, h5ref)
    tree = ET.ElementTree(root)
    ET.indent(tree)
    tree.write(xdmf_path, xml_declaration=True, encoding="utf-8")
    return xdmf_path
