//! Episodes and the MCAP recording format: round trips, foreign bags and every
//! kind of bad input.

use crate::common;

use std::collections::BTreeMap;
use std::path::Path;

use kubm::recording::msgs::{JointState, RosMessage};
use kubm::recording::*;
use kubm::sim::tasks::TaskKind;

fn no_info() -> BTreeMap<String, String> {
    BTreeMap::new()
}

/// Compares episodes field by field, naming the first that differs.
fn assert_same_episodes(got: &[Episode], want: &[Episode]) {
    assert_eq!(got.len(), want.len(), "episode count");
    for (i, (g, w)) in got.iter().zip(want).enumerate() {
        assert!(
            g.meta == w.meta,
            "episode {i}: meta differs: {:?} vs {:?}",
            g.meta,
            w.meta
        );
        assert!(g.stamps_ns == w.stamps_ns, "episode {i}: stamps differ");
        assert!(g.q == w.q, "episode {i}: q differs");
        assert!(g.a == w.a, "episode {i}: a differs");
        assert!(g.frames == w.frames, "episode {i}: frames differ");
        assert!(g.tracks == w.tracks, "episode {i}: tracks differ");
        assert!(g.features == w.features, "episode {i}: features differ");
    }
}

fn read(bytes: &[u8]) -> Result<Recording, RecordingError> {
    read_recording_bytes(bytes, Path::new("test.mcap"), &ReadConfig::default())
}

#[test]
fn round_trip_preserves_every_stream() {
    let mut eps = common::small_episodes(TaskKind::Relocate, 2, 12);
    eps[1] = common::with_features(eps[1].clone(), 5);
    eps[0].meta.events.push(EpisodeEvent {
        step: 3,
        kind: EventKind::Blackout {
            until_step: Some(5),
        },
    });
    let bytes = encode_recording(&eps, &TopicMap::default(), &no_info()).unwrap();
    let rec = read(&bytes).unwrap();
    assert!(rec.native);
    assert_eq!(rec.episodes.len(), 2);
    assert_same_episodes(&rec.episodes, &eps);
    assert_eq!(
        rec.info.get("format_version").map(String::as_str),
        Some("1")
    );
}

#[test]
fn written_file_is_indexed_zstd_ros2() {
    let eps = common::small_episodes(TaskKind::Open, 1, 8);
    let bytes = encode_recording(&eps, &TopicMap::default(), &no_info()).unwrap();
    let summary = mcap::Summary::read(&bytes)
        .unwrap()
        .expect("summary section");
    let stats = summary.stats.expect("statistics");
    // camera_info, image, joint_states, joint_commands, tracks, annotations per step.
    assert_eq!(stats.message_count, 8 * 6);
    assert!(!summary.chunk_indexes.is_empty());
    assert!(
        summary
            .chunk_indexes
            .iter()
            .all(|c| c.compression == "zstd")
    );
    assert_eq!(
        summary.metadata_indexes.len(),
        2,
        "one recording record and one per episode"
    );
    for s in summary.schemas.values() {
        assert_eq!(s.encoding, "ros2msg");
        assert!(!s.data.is_empty());
    }
    for m in mcap::MessageStream::new(&bytes).unwrap() {
        let m = m.unwrap();
        assert!(m.log_time > 0);
        assert_eq!(m.channel.message_encoding, "cdr");
    }
    let header = mcap::read::LinearReader::new(&bytes)
        .unwrap()
        .next()
        .unwrap()
        .unwrap();
    match header {
        mcap::records::Record::Header(h) => assert_eq!(h.profile, "ros2"),
        other => panic!("first record is {other:?}"),
    }
}

#[test]
fn truncated_file_names_the_file() {
    let eps = common::small_episodes(TaskKind::Relocate, 1, 8);
    let bytes = encode_recording(&eps, &TopicMap::default(), &no_info()).unwrap();
    for cut in [bytes.len() / 2, bytes.len() - 3, 10, 0] {
        let e = read(&bytes[..cut]).unwrap_err();
        let msg = e.to_string();
        assert!(matches!(e, RecordingError::Mcap { .. }), "cut {cut}: {msg}");
        assert!(msg.contains("test.mcap"), "{msg}");
    }
}

#[test]
fn corrupted_chunk_fails_its_crc() {
    let eps = common::small_episodes(TaskKind::Relocate, 1, 8);
    let mut bytes = encode_recording(&eps, &TopicMap::default(), &no_info()).unwrap();
    let summary = mcap::Summary::read(&bytes).unwrap().unwrap();
    let chunk = &summary.chunk_indexes[0];
    // Flip a byte in the middle of the compressed records.
    let at = (chunk.chunk_start_offset + chunk.chunk_length / 2) as usize;
    bytes[at] ^= 0x55;
    let e = read(&bytes).unwrap_err();
    let msg = e.to_string();
    assert!(matches!(e, RecordingError::Mcap { .. }), "{msg}");
    assert!(
        msg.contains("CRC") || msg.to_lowercase().contains("decompress"),
        "{msg}"
    );
}

#[test]
fn wrong_schema_is_named() {
    let eps = common::small_episodes(TaskKind::Relocate, 1, 4);
    let good = encode_recording(&eps, &TopicMap::default(), &no_info()).unwrap();
    // Publish the joint states under another type's schema.
    let mut out = std::io::Cursor::new(Vec::new());
    {
        let mut w = mcap::WriteOptions::new().create(&mut out).unwrap();
        let sid = w
            .add_schema("geometry_msgs/msg/Twist", "ros2msg", b"float64 x\n")
            .unwrap();
        let cid = w
            .add_channel(sid, "/kubm/joint_states", "cdr", &BTreeMap::new())
            .unwrap();
        let header = mcap::records::MessageHeader {
            channel_id: cid,
            sequence: 1,
            log_time: 5,
            publish_time: 5,
        };
        w.write_to_known_channel(&header, &[0, 1, 0, 0]).unwrap();
        w.finish().unwrap();
    }
    let e = read(out.get_ref()).unwrap_err();
    let msg = e.to_string();
    assert!(matches!(e, RecordingError::Schema { .. }), "{msg}");
    assert!(
        msg.contains("/kubm/joint_states") && msg.contains("sensor_msgs/msg/JointState"),
        "{msg}"
    );
    assert!(read(&good).is_ok());
}

#[test]
fn missing_topic_is_named() {
    let eps = common::small_episodes(TaskKind::Relocate, 1, 4);
    let bytes = encode_recording(&eps, &TopicMap::default(), &no_info()).unwrap();
    let edited = common::rewrite(&bytes, |topic, _, d| {
        (topic != "/kubm/joint_commands").then_some(d)
    });
    let e = read(&edited).unwrap_err();
    let msg = e.to_string();
    assert!(matches!(e, RecordingError::MissingTopic { .. }), "{msg}");
    assert!(
        msg.contains("/kubm/joint_commands") && msg.contains("--topic-map"),
        "{msg}"
    );
}

#[test]
fn mismatched_lengths_are_reported() {
    let eps = common::small_episodes(TaskKind::Relocate, 1, 6);
    let bytes = encode_recording(&eps, &TopicMap::default(), &no_info()).unwrap();
    let edited = common::rewrite(&bytes, |topic, seq, d| {
        (!(topic == "/kubm/camera/tracks" && seq == 3)).then_some(d)
    });
    let e = read(&edited).unwrap_err();
    let msg = e.to_string();
    assert!(matches!(e, RecordingError::Mismatch { .. }), "{msg}");
    assert!(
        msg.contains("/kubm/camera/tracks")
            && msg.contains("5 messages")
            && msg.contains("expected 6"),
        "{msg}"
    );
}

#[test]
fn nan_in_a_message_is_rejected_on_read_and_write() {
    let eps = common::small_episodes(TaskKind::Relocate, 1, 6);
    let bytes = encode_recording(&eps, &TopicMap::default(), &no_info()).unwrap();
    let edited = common::rewrite(&bytes, |topic, seq, d| {
        if topic == "/kubm/joint_states" && seq == 2 {
            let mut m = JointState::decode(&d).unwrap();
            m.position[4] = f64::NAN;
            Some(m.encode())
        } else {
            Some(d)
        }
    });
    let e = read(&edited).unwrap_err();
    let msg = e.to_string();
    assert!(matches!(e, RecordingError::Invalid { .. }), "{msg}");
    assert!(
        msg.contains("q[step 1][4]") && msg.contains("finite"),
        "{msg}"
    );

    let mut bad = eps.clone();
    bad[0].a.data[7] = f64::INFINITY;
    let e = encode_recording(&bad, &TopicMap::default(), &no_info()).unwrap_err();
    assert!(e.to_string().contains("a[step 0][7]"), "{e}");
}

#[test]
fn garbage_message_bytes_give_a_field_error() {
    let eps = common::small_episodes(TaskKind::Relocate, 1, 4);
    let bytes = encode_recording(&eps, &TopicMap::default(), &no_info()).unwrap();
    let edited = common::rewrite(&bytes, |topic, seq, d| {
        if topic == "/kubm/camera/tracks" && seq == 1 {
            Some(d[..d.len() / 2].to_vec())
        } else {
            Some(d)
        }
    });
    let e = read(&edited).unwrap_err();
    let msg = e.to_string();
    assert!(matches!(e, RecordingError::Message { .. }), "{msg}");
    assert!(
        msg.contains("/kubm/camera/tracks") && msg.contains("field"),
        "{msg}"
    );
}

#[test]
fn overlapping_episodes_are_refused() {
    let mut eps = common::small_episodes(TaskKind::Relocate, 2, 4);
    eps[1].stamps_ns = eps[0].stamps_ns.clone();
    let e = encode_recording(&eps, &TopicMap::default(), &no_info()).unwrap_err();
    assert!(e.to_string().contains("must not overlap"), "{e}");
}

#[test]
fn failed_write_leaves_nothing_behind() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("out.mcap");
    let eps = common::small_episodes(TaskKind::Relocate, 1, 4);
    write_recording(&path, &eps, &TopicMap::default(), &no_info()).unwrap();
    let before = std::fs::read(&path).unwrap();

    let mut bad = eps.clone();
    bad[0].q.data[0] = f64::NAN;
    assert!(write_recording(&path, &bad, &TopicMap::default(), &no_info()).is_err());
    assert_eq!(
        std::fs::read(&path).unwrap(),
        before,
        "the old file must be intact"
    );
    assert_eq!(
        common::files_in(dir.path()),
        vec!["out.mcap".to_string()],
        "no temporary files left"
    );

    let missing_dir = dir.path().join("no/such/dir/out.mcap");
    let e = write_recording(&missing_dir, &eps, &TopicMap::default(), &no_info()).unwrap_err();
    assert!(e.to_string().contains("no/such/dir/out.mcap"), "{e}");
}

#[test]
fn custom_topic_names_round_trip_through_a_topic_map() {
    let eps = common::small_episodes(TaskKind::Reorient, 1, 5);
    let topics = TopicMap {
        joint_states: "/arm/joint_states".into(),
        joint_commands: "/arm/joint_targets".into(),
        image: "/wrist_cam/image/compressed".into(),
        camera_info: "/wrist_cam/camera_info".into(),
        ..TopicMap::default()
    };
    let bytes = encode_recording(&eps, &topics, &no_info()).unwrap();
    assert!(matches!(
        read(&bytes),
        Err(RecordingError::MissingTopic { .. })
    ));
    let cfg = ReadConfig {
        topics,
        ..ReadConfig::default()
    };
    let rec = read_recording_bytes(&bytes, Path::new("x.mcap"), &cfg).unwrap();
    assert_same_episodes(&rec.episodes, &eps);
}

#[test]
fn topic_map_file_errors_name_the_file() {
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path().join("topics.toml");
    std::fs::write(&p, "[topics]\njoint_state = \"/x\"\n").unwrap();
    let e = ReadConfig::load(&p).unwrap_err().to_string();
    assert!(
        e.contains("topics.toml") && e.contains("joint_state"),
        "{e}"
    );
    std::fs::write(
        &p,
        "[topics]\njoint_states = \"/robot/js\"\n[episode]\ntask = \"pour\"\n",
    )
    .unwrap();
    let cfg = ReadConfig::load(&p).unwrap();
    assert_eq!(cfg.topics.joint_states, "/robot/js");
    assert_eq!(
        cfg.topics.joint_commands,
        TopicMap::default().joint_commands
    );
    assert_eq!(cfg.episode.task, "pour");
}

#[test]
fn episode_validation_names_fields() {
    let ep = common::small_episodes(TaskKind::Open, 1, 4).remove(0);
    let mut e = ep.clone();
    e.frames.pop();
    assert_eq!(e.validate().unwrap_err().field, "frames");
    let mut e = ep.clone();
    e.stamps_ns[2] = e.stamps_ns[1];
    assert_eq!(e.validate().unwrap_err().field, "stamps[2]");
    let mut e = ep.clone();
    e.tracks.as_mut().unwrap().points_px[5][1] = f32::NAN;
    assert_eq!(e.validate().unwrap_err().field, "tracks[step 0][point 5]");
    let mut e = ep.clone();
    e.meta.events.push(EpisodeEvent {
        step: 9,
        kind: EventKind::GoalMoved { goal: vec![0.0] },
    });
    assert_eq!(e.validate().unwrap_err().field, "meta.events[0].step");
    let mut e = ep;
    e.a.dim = 3;
    assert_eq!(e.validate().unwrap_err().field, "a");
}

#[test]
fn same_named_type_with_another_layout_is_refused() {
    let eps = common::small_episodes(TaskKind::Relocate, 1, 4);
    let good = encode_recording(&eps, &TopicMap::default(), &no_info()).unwrap();
    // Rewrite the file with a JointState schema whose effort field is float32.
    let mut out = std::io::Cursor::new(Vec::new());
    {
        let mut w = mcap::WriteOptions::new().create(&mut out).unwrap();
        let mut ids = BTreeMap::new();
        for msg in mcap::MessageStream::new(&good).unwrap() {
            let msg = msg.unwrap();
            let ch = &msg.channel;
            let id = *ids.entry(ch.topic.clone()).or_insert_with(|| {
                let s = ch.schema.as_ref().unwrap();
                let text = String::from_utf8_lossy(&s.data)
                    .replace("float64[] effort", "float32[] effort");
                let sid = w.add_schema(&s.name, &s.encoding, text.as_bytes()).unwrap();
                w.add_channel(sid, &ch.topic, "cdr", &BTreeMap::new())
                    .unwrap()
            });
            let h = mcap::records::MessageHeader {
                channel_id: id,
                sequence: msg.sequence,
                log_time: msg.log_time,
                publish_time: msg.log_time,
            };
            w.write_to_known_channel(&h, &msg.data).unwrap();
        }
        w.finish().unwrap();
    }
    let e = read(out.get_ref()).unwrap_err();
    let msg = e.to_string();
    assert!(matches!(e, RecordingError::Schema { .. }), "{msg}");
    assert!(
        msg.contains("float32[] effort") && msg.contains("/kubm/joint_"),
        "{msg}"
    );
}

#[test]
fn an_empty_recording_is_refused() {
    let e = encode_recording(&[], &TopicMap::default(), &no_info()).unwrap_err();
    assert!(e.to_string().contains("no episodes"), "{e}");
}

/// Found by fuzzing: a chunk header that declares an absurd uncompressed size
/// made the MCAP reader try to allocate it.
#[test]
fn absurd_chunk_size_is_an_error_not_an_abort() {
    let eps = common::small_episodes(TaskKind::Relocate, 1, 4);
    let mut bytes = encode_recording(&eps, &TopicMap::default(), &no_info()).unwrap();
    let summary = mcap::Summary::read(&bytes).unwrap().unwrap();
    // Chunk record: opcode (1) + length (8) + start (8) + end (8) + uncompressed_size (8).
    let at = summary.chunk_indexes[0].chunk_start_offset as usize + 1 + 8 + 8 + 8;
    bytes[at..at + 8].copy_from_slice(&0x2f6d_6163_2f00_0009u64.to_le_bytes());
    let e = read(&bytes).unwrap_err();
    let msg = e.to_string();
    assert!(matches!(e, RecordingError::Corrupt { .. }), "{msg}");
    assert!(
        msg.contains("declares") && msg.contains("test.mcap"),
        "{msg}"
    );
}

/// Inputs the fuzzer once crashed on must now give clean errors.
#[test]
fn fuzz_regressions_give_errors() {
    let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("fuzz/regressions");
    let mut n = 0;
    for entry in std::fs::read_dir(dir).unwrap() {
        let p = entry.unwrap().path();
        if p.extension().is_some_and(|e| e == "mcap") {
            let bytes = std::fs::read(&p).unwrap();
            assert!(read(&bytes).is_err(), "{}", p.display());
            n += 1;
        }
    }
    assert!(n > 0);
}

#[test]
fn indexed_open_reads_the_same_episodes_as_the_whole_file_reader() {
    let dir = tempfile::tempdir().unwrap();
    let mut files: Vec<std::path::PathBuf> = ["relocate", "reorient", "open"]
        .iter()
        .map(|t| Path::new(env!("CARGO_MANIFEST_DIR")).join(format!("recordings/{t}_sample.mcap")))
        .collect();
    let mut eps = common::small_episodes(TaskKind::Relocate, 5, 12);
    eps[2].meta.events.clear();
    let written = dir.path().join("five.mcap");
    write_recording(&written, &eps, &TopicMap::default(), &no_info()).unwrap();
    files.push(written);
    for f in &files {
        let whole = read_recording(f, &ReadConfig::default()).unwrap();
        let mut idx = IndexedRecording::open(f, &ReadConfig::default())
            .unwrap()
            .expect("our files carry indexes");
        assert_eq!(idx.len(), whole.episodes.len());
        assert_eq!(idx.info, whole.info);
        // Any order: each episode reads only its own chunks.
        let got: Vec<Episode> = (0..idx.len())
            .rev()
            .map(|i| idx.episode(i).unwrap())
            .rev()
            .collect();
        assert_same_episodes(&got, &whole.episodes);
        let e = idx.episode(idx.len()).unwrap_err().to_string();
        assert!(e.contains("does not exist"), "{e}");
    }
}

#[test]
fn indexed_open_of_damaged_files_errs_or_falls_back_and_never_panics() {
    let sample = Path::new(env!("CARGO_MANIFEST_DIR")).join("recordings/relocate_sample.mcap");
    let bytes = std::fs::read(&sample).unwrap();
    let cfg = ReadConfig::default();
    // No footer: not indexed.
    let cut = std::io::Cursor::new(bytes[..bytes.len() / 2].to_vec());
    assert!(
        IndexedRecording::from_reader(cut, &sample, &cfg)
            .unwrap()
            .is_none()
    );
    // Bytes of the summary and footer flipped one at a time (and a spread of
    // bytes in the data): an error or episodes, never a panic.
    let summary_from = bytes.len().saturating_sub(6000);
    let mut outcomes = [0usize; 3];
    let positions: Vec<usize> = (summary_from..bytes.len())
        .step_by(7)
        .chain(bytes.len() - 64..bytes.len())
        .chain((0..summary_from).step_by(4999))
        .collect();
    for &i in &positions {
        let mut b = bytes.clone();
        b[i] ^= 0xA5;
        match IndexedRecording::from_reader(std::io::Cursor::new(b), &sample, &cfg) {
            Ok(Some(mut r)) => {
                outcomes[0] += 1;
                if let Ok(ep) = r.episode(i % r.len()) {
                    assert!(ep.validate().is_ok());
                }
            }
            Ok(None) => outcomes[1] += 1,
            Err(e) => {
                outcomes[2] += 1;
                assert!(e.to_string().contains("relocate_sample.mcap"), "{e}");
            }
        }
    }
    assert!(
        outcomes[2] > 0,
        "some damage must be reported: {outcomes:?}"
    );
}
