//! Training (issue "Training", SPEC §4): `train-waypoints` (CWP on the viewpoint graphs),
//! `pretrain` (MLM, HSAP, GAHP on cached teacher-forced rollouts) and `finetune` (online, teacher
//! → student forcing), on one run-directory format with exact resume ([`state`]).

pub mod collective;
pub mod config;
pub mod dropout;
pub mod finetune;
pub mod goal_room;
pub mod grounding;
pub mod landmark;
pub mod losses;
pub mod mlm;
pub mod node_aux;
pub mod optim;
pub mod plot;
pub mod pretrain;
pub mod rollout;
pub mod room_head;
pub mod state;
pub mod waypoints;
