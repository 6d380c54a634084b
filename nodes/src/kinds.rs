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
        PortKind {
            name: "regions",
            doc: "Region of every node of the generic model, at each level: hard id and soft weights.",
            columns: vec![
                col("level", Utf8, "`coarse` or `fine`"),
                col("vertex", UInt32, "node index in that level"),
                col("region", Utf8, "region with the largest weight"),
                ColumnSpec { name: "weights", ty: ColType::FloatList, doc: "soft weight of each region (sums to 1), in the order of faceflow's 14 regions" },
            ],
            extra: ExtraColumns::Allowed,
        },
        PortKind {
            name: "feature_points",
            doc: "Named feature points of the generic model (about 30 in the paper; 38 here).",
            columns: vec![
                col("name", Utf8, "short name, e.g. nose_tip"),
                col("vertex", UInt32, "node index (the same at coarse and fine level)"),
            ],
            extra: ExtraColumns::Allowed,
        },
        PortKind {
            name: "stencils",
            doc: "A sparse linear map from coarse to fine nodes: fine node = sum of weights x parent nodes.",
            columns: vec![
                col("vertex", UInt32, "fine node"),
                ColumnSpec { name: "parents", ty: ColType::Any, doc: "coarse nodes (List<UInt32>)" },
                ColumnSpec { name: "weights", ty: ColType::FloatList, doc: "their weights (sum to 1)" },
            ],
            extra: ExtraColumns::Allowed,
        },
        PortKind {
            name: "shape_weights",
            doc: "Ground-truth expression weights: one row per ARKit shape per frame.",
            columns: vec![subject(), frame(), col("shape", Utf8, "ARKit shape name"), col("weight", Float64, "blend weight")],
            extra: ExtraColumns::Allowed,
        },
        PortKind {
            name: "pose",
            doc: "Ground-truth head pose per frame: small motion (rotation vector, translation in the ICT frame) and the full object-to-camera transform.",
            columns: vec![
                subject(),
                frame(),
                col("t", Float64, "time, s"),
                col("rx", Float64, "rotation vector x, rad"),
                col("ry", Float64, "rotation vector y, rad"),
                col("rz", Float64, "rotation vector z, rad"),
                col("tx", Float64, "translation x, mm"),
                col("ty", Float64, "translation y, mm"),
                col("tz", Float64, "translation z, mm"),
            ],
            extra: ExtraColumns::Allowed,
        },
        PortKind {
            name: "identity",
            doc: "Identity weights of each synthetic subject (one row per ICT identity mode).",
            columns: vec![subject(), col("mode", UInt32, "identity mode"), col("weight", Float64, "weight, in standard deviations")],
            extra: ExtraColumns::Allowed,
        },
        PortKind {
            name: "correspondence",
            doc: "ICT-FaceKit vertex of each named feature point of the generic model.",
            columns: vec![col("name", Utf8, "feature point"), col("vertex", UInt32, "ICT vertex")],
            extra: ExtraColumns::Allowed,
        },
        PortKind {
            name: "normalization",
            doc: "How `normalize` scaled each frame: base face size and the frame's centroid (mm).",
            columns: vec![subject(), frame(), col("scale", Float64, "base face size, mm"), col("cx", Float64, "centroid x"), col("cy", Float64, "centroid y"), col("cz", Float64, "centroid z")],
            extra: ExtraColumns::Allowed,
        },
        PortKind {
            name: "grbf",
            doc: "GRBF mapping coefficients B^s (eq. 2): one row per output dimension per subject.",
            columns: vec![subject(), col("row", UInt32, "output dimension"), ColumnSpec { name: "values", ty: ColType::FloatList, doc: "N basis, constant, e linear coefficients" }],
            extra: ExtraColumns::Allowed,
        },
        PortKind {
            name: "style_vectors",
            doc: "Style vectors b^s (eq. 3-4): one row per subject.",
            columns: vec![subject(), ColumnSpec { name: "values", ty: ColType::FloatList, doc: "b^s" }],
            extra: ExtraColumns::Allowed,
        },
        PortKind {
            name: "style_tensor",
            doc: "The tensor A of eq. 3: one row per style component j, vec(A_j) column-major.",
            columns: vec![col("component", UInt32, "j"), col("rows", UInt32, "d"), col("cols", UInt32, "N + e + 1"), ColumnSpec { name: "values", ty: ColType::FloatList, doc: "vec(A_j)" }],
            extra: ExtraColumns::Allowed,
        },
        PortKind {
            name: "capture",
            doc: "Camera images of a capture in capture order (SPEC §4): one row per image. The calibration travels in the schema metadata `faceflow.calibration` as calibration.toml text.",
            columns: vec![
                subject(),
                col("image", UInt32, "image number in capture order, from 0"),
                col("width", UInt32, "pixels"),
                col("height", UInt32, "pixels"),
                col("bit_depth", UInt32, "meaningful bits"),
                col("pixels", Binary, "row-major u16 little-endian values, 0..2^bit_depth-1"),
            ],
            extra: ExtraColumns::Allowed,
        },
        PortKind {
            name: "textures",
            doc: "Colour images of a capture, one per 3-D frame.",
            columns: vec![subject(), frame(), col("width", UInt32, "pixels"), col("height", UInt32, "pixels"), col("rgb", Binary, "row-major RGB, 8 bits per channel")],
            extra: ExtraColumns::Allowed,
        },
        PortKind {
            name: "landmarks",
            doc: "Feature points clicked on frame 0 (landmarks.csv).",
            columns: vec![subject(), col("name", Utf8, "feature point name"), col("u", Float64, "pixel column"), col("v", Float64, "pixel row")],
            extra: ExtraColumns::Allowed,
        },
        PortKind {
            name: "depth_errors",
            doc: "eval.depth: decoded points against the truth surface, one row per 3-D frame.",
            columns: vec![
                subject(),
                frame(),
                col("points", UInt32, "points evaluated"),
                col("rms_mm", Float64, "RMS distance to the truth surface"),
                col("median_mm", Float64, "median distance"),
                col("p99_mm", Float64, "99th percentile"),
                col("max_mm", Float64, "largest distance"),
                col("over_outlier", UInt32, "points farther than outlier_mm"),
                col("completeness", Float64, "decoded / measurable face pixels"),
            ],
            extra: ExtraColumns::Allowed,
        },
        PortKind {
            name: "transform",
            doc: "A similarity per subject, generic model frame -> camera frame: x_cam = scale * R x_model + t.",
            columns: vec![
                subject(),
                col("scale", Float64, "uniform scale"),
                col("r00", Float64, "rotation R, row 0 column 0; then r01 .. r22 row by row"),
                col("r01", Float64, "R[0][1]"),
                col("r02", Float64, "R[0][2]"),
                col("r10", Float64, "R[1][0]"),
                col("r11", Float64, "R[1][1]"),
                col("r12", Float64, "R[1][2]"),
                col("r20", Float64, "R[2][0]"),
                col("r21", Float64, "R[2][1]"),
                col("r22", Float64, "R[2][2]"),
                col("tx", Float64, "translation x, mm"),
                col("ty", Float64, "translation y, mm"),
                col("tz", Float64, "translation z, mm"),
            ],
            extra: ExtraColumns::Allowed,
        },
        PortKind {
            name: "tracking_errors",
            doc: "eval.tracking: tracked mesh against truth, one row per 3-D frame. Drift compares each tracked vertex with the truth point it was anchored to at the first frame (barycentric on a truth triangle), moved with the truth.",
            columns: vec![
                subject(),
                frame(),
                col("vertices", UInt32, "tracked vertices evaluated (over the face region)"),
                col("drift_mean_mm", Float64, "mean correspondence drift"),
                col("drift_p95_mm", Float64, "95th percentile of the drift"),
                col("drift_max_mm", Float64, "largest drift"),
                col("surface_mean_mm", Float64, "mean distance of the tracked vertices to the truth surface"),
                col("surface_p95_mm", Float64, "95th percentile of that distance"),
                col("surface_p99_mm", Float64, "99th percentile of that distance"),
            ],
            extra: ExtraColumns::Allowed,
        },
        PortKind {
            name: "sequence_errors",
            doc: "eval.sequence: a synthesised sequence against the truth of the same performance, one row per frame (anchored on the truth surface at frame 0, or vertex to vertex). Columns baseline_mean_mm, baseline_p95_mm and baseline_max_mm follow when a baseline was evaluated.",
            columns: vec![
                subject(),
                frame(),
                col("vertices", UInt32, "vertices evaluated"),
                col("mean_mm", Float64, "mean error"),
                col("p95_mm", Float64, "95th percentile of the error"),
                col("max_mm", Float64, "largest error"),
                col("surface_mean_mm", Float64, "mean distance to the truth surface"),
                col("align_rotation_deg", Float64, "rotation of the frame-0 alignment (0 without align)"),
                col("align_translation_mm", Float64, "translation of the frame-0 alignment"),
            ],
            extra: ExtraColumns::Allowed,
        },
        PortKind {
            name: "rig_params",
            doc: "track.coarse: the coarse rig's parameters per frame, with the head pose and the fit's quality.",
            columns: vec![
                subject(),
                frame(),
                col("status", Utf8, "`ok`, or `lost: REASON` (the frame keeps the last good solution)"),
                col("jaw_open", Float64, "degrees; then one Float64 column per rig parameter (mm of its main feature point), pose_rx .. pose_tz (rotation vector, rad; translation, mm; model -> camera), inlier_fraction, rms_mm, coverage, iterations"),
            ],
            extra: ExtraColumns::Allowed,
        },
    ]
}
