//! A Foxglove / Lichtblick layout for the annotated recordings kubm exports,
//! so they open ready to read: the camera image with the tracked, predicted
//! and replanned points, the monitor's error plotted against the replan
//! threshold, the replan triggers as state transitions, the joints' measured
//! and commanded positions, and the episode's events.
//!
//! The layout is the `LayoutData` both apps import: `configById` (panel id
//! `Type!name` to its settings), a `layout` tree of row/column splits whose
//! leaves are those ids, `globalVariables`, `userNodes` and `playbackConfig`.

use serde_json::{Value, json};

use crate::recording::{Episode, MONITOR_TOPIC, TopicMap};

/// Name of the MCAP metadata record holding the layout.
pub const LAYOUT_RECORD: &str = "foxglove.layout";

/// Most joints plotted (measured and commanded each); hands have up to 30.
const MAX_PLOTTED_JOINTS: usize = 30;

/// The layout for an annotated episode written with `topics`.
pub fn foxglove_layout(ep: &Episode, topics: &TopicMap) -> Value {
    let path = |topic: &str, field: &str, label: &str| {
        json!({
            "value": format!("{topic}.{field}"),
            "enabled": true,
            "timestampMethod": "receiveTime",
            "label": label,
        })
    };
    let plot = |title: &str, paths: Vec<Value>| {
        json!({
            "title": title,
            "paths": paths,
            "showXAxisLabels": true,
            "showYAxisLabels": true,
            "showLegend": true,
            "legendDisplay": "floating",
            "showPlotValuesInLegend": false,
            "isSynced": true,
            "xAxisVal": "timestamp",
            "sidebarDimension": 240,
        })
    };
    let mut joint_paths = Vec::new();
    for (i, j) in ep.meta.joints.iter().take(MAX_PLOTTED_JOINTS).enumerate() {
        joint_paths.push(path(
            &topics.joint_states,
            &format!("position[{i}]"),
            &format!("{} measured", j.name),
        ));
        joint_paths.push(path(
            &topics.joint_commands,
            &format!("position[{i}]"),
            &format!("{} commanded", j.name),
        ));
    }
    let mut threshold = path(MONITOR_TOPIC, "threshold", "replan threshold");
    threshold["color"] = json!("#e8c547");
    let mut error = path(MONITOR_TOPIC, "error", "monitor error");
    error["color"] = json!("#e85d75");
    json!({
        "configById": {
            "Image!kubm_camera": {
                "cameraState": {},
                "followMode": "follow-pose",
                "scene": {},
                "transforms": {},
                "topics": {},
                "layers": {},
                "publish": {"type": "point", "poseTopic": "/move_base_simple/goal", "pointTopic": "/clicked_point", "poseEstimateTopic": "/initialpose", "poseEstimateXDeviation": 0.5, "poseEstimateYDeviation": 0.5, "poseEstimateThetaDeviation": 0.26179939},
                "imageMode": {
                    "imageTopic": topics.image,
                    "calibrationTopic": topics.camera_info,
                    "annotations": { topics.annotations.clone(): {"visible": true} },
                },
            },
            "Plot!kubm_monitor": plot("monitor error and replan threshold", vec![error, threshold]),
            "StateTransitions!kubm_triggers": {
                "paths": [{
                    "value": format!("{MONITOR_TOPIC}.triggered"),
                    "timestampMethod": "receiveTime",
                    "label": "replan trigger",
                }],
                "isSynced": true,
            },
            "Plot!kubm_joints": plot("joints: measured and commanded", joint_paths),
            "RawMessages!kubm_events": {
                "topicPath": topics.events,
                "diffEnabled": false,
                "diffMethod": "custom",
                "diffTopicPath": "",
                "showFullMessageForDiff": false,
            },
        },
        "globalVariables": {},
        "userNodes": {},
        "playbackConfig": {"speed": 1.0},
        "layout": {
            "direction": "row",
            "first": "Image!kubm_camera",
            "second": {
                "direction": "column",
                "first": "Plot!kubm_monitor",
                "second": {
                    "direction": "column",
                    "first": "StateTransitions!kubm_triggers",
                    "second": {
                        "direction": "column",
                        "first": "Plot!kubm_joints",
                        "second": "RawMessages!kubm_events",
                        "splitPercentage": 70,
                    },
                    "splitPercentage": 20,
                },
                "splitPercentage": 35,
            },
            "splitPercentage": 55,
        },
    })
}
