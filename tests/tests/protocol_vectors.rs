//! The protocol's test vectors (docs/protocol-vectors.txt, and the same lines in
//! docs/protocol.md): one encoded message of every kind, checked both ways — each value below
//! encodes to its vector's bytes, and each vector decodes (with validation) to that value — so
//! that the document cannot drift from the code. `DDABS_RECORD_VECTORS=1` writes the file after a
//! change to a message on purpose (which is a protocol version bump).

use ddabs_common::cover::CoverGrid;
use ddabs_common::grid::{Grid, GridConvention};
use ddabs_common::growth::{
    GrowthBound, GrowthParams, MRefutation, Objective, PairStatus, RadiusMode,
};
use ddabs_common::lp::LpMethod;
use ddabs_common::protocol::{
    self, FileEntry, FileReply, FileRequest, LipschitzSpec, ParamsRequest, RecordSpec, ResultAck,
    ResultBody, RunParams, SimInfo, SimReply, SimRequest, Task, TaskKind, TaskResult, Validate,
    WorkReply, WorkRequest,
};
use ddabs_common::scenario::BoundForm;
use ddabs_common::task::{KeyedBlock, PairResult, SamplingParams};
use serde::{de::DeserializeOwned, Serialize};
use std::path::{Path, PathBuf};

fn root() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .parent()
        .unwrap()
        .to_path_buf()
}

fn info() -> SimInfo {
    SimInfo {
        model: "dcdc".into(),
        state_dim: 2,
        input_dim: 1,
        dist_dim: 0,
        tau: 0.5,
        options: "{}".into(),
    }
}

fn sampling() -> SamplingParams {
    SamplingParams {
        seed: 7,
        grid: Grid::new(GridConvention::Tile, &[0.0], &[1.0], &[0.5]).unwrap(),
        inputs: vec![vec![1.0]],
        w_bar: vec![0.25],
        samples: 4,
        growth: vec![GrowthParams {
            form: BoundForm::Affine,
            objective: Objective::Radius,
            radius_mode: RadiusMode::Theorem,
            gamma: 0.125,
            lipschitz: 2.0,
            theta_max: vec![4.0],
            cell_radius: vec![0.25],
            weight_radius: vec![0.25],
            cover: None,
        }],
        cover: None,
        pairwise: false,
    }
}

fn bound() -> GrowthBound {
    GrowthBound {
        status: PairStatus::Valid,
        center: vec![0.75],
        radius: vec![0.375],
        theta1: vec![1.5],
        theta2: vec![0.0],
        max_slope: 1.25,
        method: LpMethod::ClosedForm,
        detail: None,
        m_refuted: Some(MRefutation {
            k: 0,
            j: 1,
            slope: 3.0,
            m: 2.0,
            points: [vec![0.0, 0.5], vec![0.25, 0.5]],
        }),
    }
}

/// Encodes, and checks that the encoding decodes (validated) to the same value.
fn vector<T>(name: &str, value: T, out: &mut Vec<(String, Vec<u8>)>)
where
    T: Serialize + DeserializeOwned + Validate + PartialEq + std::fmt::Debug,
{
    let bytes = protocol::encode(&value);
    let back: T = protocol::decode(&bytes, "test", "vector")
        .unwrap_or_else(|e| panic!("vector {name} does not decode: {e}"));
    assert_eq!(back, value, "{name}");
    out.push((name.to_string(), bytes));
}

/// One message of every kind, as the document names them.
fn vectors() -> Vec<(String, Vec<u8>)> {
    let mut v = Vec::new();
    let lease = [0xa5u8; 16];
    vector(
        "WorkRequest",
        WorkRequest {
            worker: "w1".into(),
            in_flight: 2,
        },
        &mut v,
    );
    let task = Task {
        id: 9,
        revision: 0,
        lease_ms: 30_000,
        lease,
        avoid_sims: vec!["s2".into()],
        banned_sims: vec![],
        kind: TaskKind::Bounds {
            pairs: vec![(1, 0)],
        },
    };
    vector(
        "WorkReply::Task/Bounds",
        WorkReply::Task(task.clone()),
        &mut v,
    );
    let lipschitz = Task {
        kind: TaskKind::Lipschitz {
            input: 0,
            from: 0,
            to: 2,
        },
        ..task
    };
    vector(
        "WorkReply::Task/Lipschitz",
        WorkReply::Task(lipschitz),
        &mut v,
    );
    vector("WorkReply::Wait", WorkReply::Wait(250), &mut v);
    vector("WorkReply::Done", WorkReply::Done, &mut v);
    vector("ParamsRequest", ParamsRequest { revision: 1 }, &mut v);
    let params = RunParams {
        run: "r1".into(),
        revision: 0,
        model: "m".into(),
        sampling: sampling(),
        lipschitz: LipschitzSpec {
            lo: vec![0.0, -0.25],
            hi: vec![1.0, 0.25],
            batches: 2,
            pairs_per_batch: 3,
            delta: 0.01,
            coordinate: false,
        },
        record: Some(RecordSpec {
            dir: "rec".into(),
            samples: true,
            zstd: false,
        }),
        tau: 0.5,
        options: "{}".into(),
    };
    vector("RunParams", params.clone(), &mut v);
    let mut cover = params;
    cover.sampling.cover = Some(CoverGrid {
        counts: vec![2, 2],
        half_spacing: vec![0.125, 0.0625],
    });
    cover.sampling.samples = 4;
    cover.sampling.growth[0].cover = Some(ddabs_common::growth::CoverTerms {
        shrink: vec![0.125],
        padding: vec![0.0625],
        m: vec![1.0, 0.5],
    });
    cover.lipschitz.coordinate = true;
    cover.record = None;
    vector("RunParams/cover", cover, &mut v);
    let result = TaskResult {
        task: 9,
        lease,
        revision: 0,
        worker: "w1".into(),
        simulations: 4,
        sims: vec!["s1".into()],
        body: ResultBody::Bounds(vec![PairResult {
            cell: 1,
            input: 0,
            bound: bound(),
        }]),
    };
    vector("TaskResult/Bounds", result.clone(), &mut v);
    vector(
        "TaskResult/Lipschitz",
        TaskResult {
            body: ResultBody::Lipschitz(vec![1.5, 2.0]),
            ..result.clone()
        },
        &mut v,
    );
    vector(
        "TaskResult/Failed",
        TaskResult {
            body: ResultBody::Failed {
                message: "no simulator".into(),
                fatal: true,
            },
            ..result
        },
        &mut v,
    );
    vector("ResultAck::Accepted", ResultAck::Accepted, &mut v);
    vector(
        "ResultAck::Ignored",
        ResultAck::Ignored("stale".into()),
        &mut v,
    );
    vector(
        "ResultAck::Rejected",
        ResultAck::Rejected("lease".into()),
        &mut v,
    );
    vector("SimRequest::Info", SimRequest::Info(info()), &mut v);
    vector(
        "SimRequest::Points",
        SimRequest::Points {
            tau: 0.5,
            options: "{}".into(),
            xs: vec![1.0, 5.0],
            us: vec![1.0],
            ws: vec![],
        },
        &mut v,
    );
    vector(
        "SimRequest::Keyed",
        SimRequest::Keyed {
            tau: 0.5,
            options: "{}".into(),
            seed: 3,
            n: 2,
            blocks: vec![KeyedBlock {
                stream: 1,
                cell: 4,
                input: 0,
                start: 0,
                count: 2,
                lo: vec![0.0, 1.0],
                hi: vec![0.5, 1.5],
                u: vec![1.0],
                extra: vec![0.25, 1.25],
            }],
        },
        &mut v,
    );
    vector("SimReply::Info", SimReply::Info(info()), &mut v);
    vector(
        "SimReply::Successors",
        SimReply::Successors(vec![1.5, 4.75]),
        &mut v,
    );
    vector("SimReply::Error", SimReply::Error("tau".into()), &mut v);
    vector(
        "FileRequest::List",
        FileRequest::List { close: true },
        &mut v,
    );
    vector(
        "FileRequest::Chunk",
        FileRequest::Chunk {
            name: "w1.mcap".into(),
            offset: 0,
            len: 4,
        },
        &mut v,
    );
    vector(
        "FileReply::List",
        FileReply::List {
            folder: "rec".into(),
            files: vec![FileEntry {
                name: "w1.mcap".into(),
                size: 4,
                sha256: "0".repeat(64),
            }],
        },
        &mut v,
    );
    vector(
        "FileReply::Chunk",
        FileReply::Chunk(vec![1, 2, 3, 4]),
        &mut v,
    );
    vector("FileReply::Error", FileReply::Error("name".into()), &mut v);
    v
}

fn hex(bytes: &[u8]) -> String {
    bytes.iter().map(|b| format!("{b:02x}")).collect()
}

/// The file's text: a comment, then `name hex` per line.
fn render(vectors: &[(String, Vec<u8>)]) -> String {
    let mut s = String::from(
        "# ddabs protocol test vectors (docs/protocol.md, \"Test vectors\"): one message per line,\n\
         # its name, a space, then the whole payload in hex (the u32 version prefix included).\n",
    );
    for (name, bytes) in vectors {
        s.push_str(&format!("{name} {}\n", hex(bytes)));
    }
    s
}

#[test]
fn every_message_kind_has_a_vector_that_encodes_and_decodes_both_ways() {
    let ours = vectors();
    let path = root().join("docs/protocol-vectors.txt");
    let text = render(&ours);
    if std::env::var_os("DDABS_RECORD_VECTORS").is_some() {
        std::fs::write(&path, &text).unwrap();
    }
    let file = std::fs::read_to_string(&path).expect("docs/protocol-vectors.txt");
    // the file's vectors, decoded from hex: the same names, the same bytes
    let theirs: Vec<(String, Vec<u8>)> = file
        .lines()
        .filter(|l| !l.starts_with('#') && !l.is_empty())
        .map(|l| {
            let (name, h) = l.split_once(' ').expect("name hex");
            let bytes = (0..h.len())
                .step_by(2)
                .map(|i| u8::from_str_radix(&h[i..i + 2], 16).expect("hex"))
                .collect();
            (name.to_string(), bytes)
        })
        .collect();
    assert_eq!(
        theirs.iter().map(|t| &t.0).collect::<Vec<_>>(),
        ours.iter().map(|t| &t.0).collect::<Vec<_>>(),
        "the file names other vectors (DDABS_RECORD_VECTORS=1 rewrites it)"
    );
    for ((name, want), (_, got)) in ours.iter().zip(&theirs) {
        assert_eq!(
            hex(got),
            hex(want),
            "vector {name} differs from the code's encoding"
        );
    }
    // and every vector line stands in the document too
    let doc = std::fs::read_to_string(root().join("docs/protocol.md")).unwrap();
    for line in text.lines().filter(|l| !l.starts_with('#')) {
        assert!(
            doc.contains(line),
            "docs/protocol.md lacks the vector line {line}"
        );
    }
}

/// The version prefix is what the document says: 4 bytes little-endian, then the message.
#[test]
fn a_vector_starts_with_the_protocol_version() {
    for (name, bytes) in vectors() {
        assert_eq!(
            u32::from_le_bytes(bytes[..4].try_into().unwrap()),
            protocol::PROTOCOL_VERSION,
            "{name}"
        );
    }
    // SimReply::Error("tau"): version, variant 2, length 3, "tau"
    let e = protocol::encode(&SimReply::Error("tau".into()));
    assert_eq!(hex(&e[4..]), "020000000300000000000000746175");
}
