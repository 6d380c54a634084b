//! Per-subject ops: inputs are split by subject, except ports declared `whole`, which
//! every partition sees entire (a model, a calibration) and which add no partitions.

use std::sync::Arc;

use arrow_array::{RecordBatch, StringArray, UInt32Array};
use arrow_schema::{DataType, Field, Schema};
use faceflow_engine::*;

fn rows(subjects: &[&str], frames: &[u32]) -> RecordBatch {
    let schema =
        Schema::new(vec![Field::new("subject", DataType::Utf8, false), Field::new("frame", DataType::UInt32, false)]);
    RecordBatch::try_new(
        Arc::new(schema),
        vec![Arc::new(StringArray::from(subjects.to_vec())), Arc::new(UInt32Array::from(frames.to_vec()))],
    )
    .unwrap()
}

struct Source {
    name: &'static str,
    subjects: &'static [&'static str],
}

impl Op for Source {
    fn name(&self) -> &'static str {
        self.name
    }
    fn doc(&self) -> &'static str {
        "test source"
    }
    fn version(&self) -> u32 {
        1
    }
    fn outputs(&self) -> Vec<PortDecl> {
        vec![PortDecl::new("out", "rows", "rows")]
    }
    fn run(&self, _ctx: &RunCtx<'_>, _inputs: &Inputs) -> Result<Outputs, OpError> {
        let frames: Vec<u32> = (0..self.subjects.len() as u32).collect();
        Ok(Outputs::from([("out".to_string(), rows(self.subjects, &frames))]))
    }
}

/// Per subject: one row whose frame is 100 x (rows of `model`) + (rows of `data`).
struct PerSubject;

impl Op for PerSubject {
    fn name(&self) -> &'static str {
        "test.per"
    }
    fn doc(&self) -> &'static str {
        "per-subject counter"
    }
    fn version(&self) -> u32 {
        1
    }
    fn inputs(&self) -> Vec<PortDecl> {
        vec![PortDecl::new("data", "rows", "split by subject"), PortDecl::new("model", "rows", "whole").whole()]
    }
    fn outputs(&self) -> Vec<PortDecl> {
        vec![PortDecl::new("out", "rows", "rows")]
    }
    fn partition(&self) -> Partition {
        Partition::PerSubject
    }
    fn run(&self, ctx: &RunCtx<'_>, inputs: &Inputs) -> Result<Outputs, OpError> {
        let n = 100 * inputs.get("model")?.num_rows() + inputs.get("data")?.num_rows();
        let s = ctx.partition.unwrap_or("none");
        Ok(Outputs::from([("out".to_string(), rows(&[s], &[n as u32]))]))
    }
}

fn registry() -> Registry {
    let mut r = Registry::new();
    r.add_kind(PortKind {
        name: "rows",
        doc: "test rows",
        columns: vec![
            ColumnSpec { name: "subject", ty: ColType::Exact(DataType::Utf8), doc: "" },
            ColumnSpec { name: "frame", ty: ColType::Exact(DataType::UInt32), doc: "" },
        ],
        extra: ExtraColumns::Allowed,
    });
    r.add(Arc::new(Source { name: "test.data", subjects: &["a", "a", "b", "b", "b"] }));
    r.add(Arc::new(Source { name: "test.model", subjects: &["generic", "generic", "generic"] }));
    r.add(Arc::new(PerSubject));
    r
}

#[test]
fn a_whole_port_reaches_every_partition_entire_and_adds_no_partition() {
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path().join("g.toml");
    std::fs::write(
        &p,
        "[nodes.d]\nop = \"test.data\"\n[nodes.m]\nop = \"test.model\"\n\
         [nodes.x]\nop = \"test.per\"\nin = { data = \"d.out\", model = \"m.out\" }\n\
         [[export]]\nfrom = \"x.out\"\npath = \"x.csv\"\n",
    )
    .unwrap();
    let reg = registry();
    let g = load(&p, &reg, &LoadOptions::default()).unwrap_or_else(|d| panic!("{d}"));
    let opts = RunOptions {
        threads: 2,
        cache: Cache::open(&dir.path().join("cache")).unwrap(),
        runs_dir: None,
        previous: None,
        progress: &Quiet,
        exports: true,
        executor: Default::default(),
    };
    let r = run(&g, &reg, &opts);
    assert!(r.ok(), "{:?}", r.failures);
    let csv = std::fs::read_to_string(dir.path().join("x.csv")).unwrap();
    assert_eq!(csv.trim(), "subject,frame\na,302\nb,303");
}
