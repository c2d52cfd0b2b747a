//! The JAAD split by video number (SPEC.md "JAAD protocol"): train 1-249,
//! test 250-346, and five folds on train.

use std::ops::RangeInclusive;

use crate::error::{Error, Result};

pub const TRAIN_VIDEOS: RangeInclusive<u32> = 1..=249;
pub const TEST_VIDEOS: RangeInclusive<u32> = 250..=346;
pub const FOLDS: u8 = 5;

/// Validation videos of fold k (1..=5). Folds 1 and 2 share video 200, as
/// in SPEC.md and the reference code.
pub fn fold_validation(fold: u8) -> Result<RangeInclusive<u32>> {
    Ok(match fold {
        1 => 200..=249,
        2 => 151..=200,
        3 => 101..=150,
        4 => 51..=100,
        5 => 1..=50,
        _ => return Err(Error::Invalid(format!("fold {fold}: expected 1..={FOLDS}"))),
    })
}

#[derive(Clone, Copy, Debug, PartialEq, Eq, clap::ValueEnum)]
pub enum Split {
    /// Videos 1-249; with a fold, those not in its validation set.
    Train,
    /// The validation videos of a fold.
    Val,
    /// Videos 250-346.
    Test,
    /// Every video, numbered or not.
    All,
}

impl Split {
    pub fn name(&self) -> &'static str {
        match self {
            Split::Train => "train",
            Split::Val => "val",
            Split::Test => "test",
            Split::All => "all",
        }
    }
}

/// A split, optionally restricted to one fold.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Subset {
    split: Split,
    fold: Option<u8>,
}

impl Subset {
    /// `val` needs a fold; `test` and `all` take none.
    pub fn new(split: Split, fold: Option<u8>) -> Result<Self> {
        if let Some(k) = fold {
            fold_validation(k)?;
        }
        match (split, fold) {
            (Split::Val, None) => Err(Error::Invalid(
                "split `val` needs a fold (--fold 1..=5)".into(),
            )),
            (Split::Test | Split::All, Some(k)) => Err(Error::Invalid(format!(
                "fold {k} applies to the train and val splits, not `{}`",
                split.name()
            ))),
            _ => Ok(Subset { split, fold }),
        }
    }

    pub fn split(&self) -> Split {
        self.split
    }

    pub fn fold(&self) -> Option<u8> {
        self.fold
    }

    /// Whether a video with this number (None: a name without one) is in.
    pub fn contains(&self, number: Option<u32>) -> bool {
        let val = self.fold.and_then(|k| fold_validation(k).ok());
        match (self.split, number) {
            (Split::All, _) => true,
            (_, None) => false,
            (Split::Test, Some(n)) => TEST_VIDEOS.contains(&n),
            (Split::Train, Some(n)) => {
                TRAIN_VIDEOS.contains(&n) && !val.is_some_and(|v| v.contains(&n))
            }
            (Split::Val, Some(n)) => val.is_some_and(|v| v.contains(&n)),
        }
    }

    /// The videos it holds, in words, for messages.
    pub fn describe(&self) -> String {
        let val = self.fold.and_then(|k| fold_validation(k).ok());
        match (self.split, val) {
            (Split::All, _) => "all videos".into(),
            (Split::Test, _) => format!("videos {}-{}", TEST_VIDEOS.start(), TEST_VIDEOS.end()),
            (Split::Train, None) => {
                format!("videos {}-{}", TRAIN_VIDEOS.start(), TRAIN_VIDEOS.end())
            }
            (Split::Train, Some(v)) => format!(
                "videos {}-{} without {}-{}",
                TRAIN_VIDEOS.start(),
                TRAIN_VIDEOS.end(),
                v.start(),
                v.end()
            ),
            (Split::Val, Some(v)) => format!("videos {}-{}", v.start(), v.end()),
            (Split::Val, None) => "no videos".into(),
        }
    }
}
