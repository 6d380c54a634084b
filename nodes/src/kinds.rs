//! The port kinds of faceflow's data model (docs/data-model.md is generated from these).
//!
//! Units are millimetres; positions are in the camera frame (OpenCV: x right, y down,
//! z forward) unless a kind says otherwise. Every per-frame table has `subject` (Utf8)
//! and `frame` (UInt32, from 0) key columns.

use arrow_schema::DataType;
use faceflow_engine::{ColType, ColumnSpec, ExtraColumns, PortKind};

fn col(name: &'static str, ty: DataType, doc: &'static str) -> ColumnSpec {
    ColumnSpec { name, ty: ColType::Exact(ty), doc }
}

fn subject() -> ColumnSpec {
    col("subject", DataType::Utf8, "subject name")
}

fn frame() -> ColumnSpec {
    col("frame", DataType::UInt32, "3-D frame number, from 0")
}

/// Every kind, by name.
pub fn all() -> Vec<PortKind> {
    use DataType::*;
    vec![
        PortKind {
            name: "points",
            doc: "Decoded 3-D points: one row per camera pixel that gave a valid point.",
            columns: vec![
                subject(),
                frame(),
                col("u", UInt16, "camera pixel column"),
                col("v", UInt16, "camera pixel row"),
                col("x", Float32, "camera-frame x, mm"),
                col("y", Float32, "camera-frame y, mm"),
                col("z", Float32, "camera-frame z (depth), mm"),
                col("quality", Float32, "fringe modulation B at the pixel (fraction of full scale)"),
            ],
            extra: ExtraColumns::Allowed,
        },
        PortKind {
            name: "mesh",
            doc: "A mesh sequence: one row per vertex per frame. Its triangles travel separately (kind `faces`).",
            columns: vec![
                subject(),
                frame(),
                col("vertex", UInt32, "vertex index"),
                col("x", Float32, "x, mm"),
                col("y", Float32, "y, mm"),
                col("z", Float32, "z, mm"),
            ],
            extra: ExtraColumns::Allowed,
        },
        PortKind {
            name: "faces",
            doc: "Triangles of a mesh: one row per triangle, vertex indices counter-clockwise seen from outside.",
            columns: vec![
                col("a", UInt32, "first vertex"),
                col("b", UInt32, "second vertex"),
                col("c", UInt32, "third vertex"),
            ],
            extra: ExtraColumns::Allowed,
        },
        PortKind {
            name: "features",
            doc: "Per-frame feature vectors (e.g. normalised nodal positions): one row per frame.",
            columns: vec![
                subject(),
                frame(),
                ColumnSpec { name: "values", ty: ColType::FloatList, doc: "the frame's vector" },
            ],
            extra: ExtraColumns::Allowed,
        },
        PortKind {
            name: "embedding",
            doc: "Low-dimensional coordinates per frame: columns x0 .. x{e-1}.",
            columns: vec![subject(), frame()],
            extra: ExtraColumns::Numbered { prefix: "x", ty: Float64 },
        },
    ]
}
