//! Operator marks typed at the recorder's terminal: single keys (or, when standard input is
//! not a terminal, one line per mark) become `/events` entries in the protocol's vocabulary
//! (`static_stand`, `calibration_flexions`, `trial:<name>` windows, free marks). Pure: the
//! command reads the keys, the [`crate::recorder::Recorder`] stamps and writes the marks.

use kneelog_mcap::{EventKind, labels};

/// `/events` label of a free operator mark (kind MARK).
pub const MARK_LABEL: &str = "mark";

/// The keys, as `record udp --help` and the start of a recording show them.
pub const KEY_HELP: &str = "marks: s = static stand begin/end, c = calibration flexions begin/end, \
t = trial begin/end (a line `t NAME` names it), m = free mark (a line `m TEXT` adds a detail), \
? = this help";

/// One mark the operator made, not yet stamped with a time.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct OperatorMark {
    /// Begin, end or mark.
    pub kind: EventKind,
    /// `/events` label.
    pub label: String,
    /// Free detail (empty for keys).
    pub detail: String,
}

impl OperatorMark {
    /// One line for the terminal echo, e.g. `BEGIN static_stand`.
    pub fn describe(&self) -> String {
        let kind = match self.kind {
            EventKind::Begin => "BEGIN",
            EventKind::End => "END",
            EventKind::Mark => "MARK",
        };
        if self.detail.is_empty() {
            format!("{kind} {}", self.label)
        } else {
            format!("{kind} {} ({})", self.label, self.detail)
        }
    }
}

/// What a key (or line) asked for.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum KeyAction {
    /// Write this mark.
    Mark(OperatorMark),
    /// Show [`KEY_HELP`].
    Help,
    /// Not a mark key (ignored; the caller may say so).
    Unknown(char),
}

/// Which windows are open: each window key alternates begin and end.
#[derive(Debug, Clone, Default)]
pub struct MarkKeys {
    static_open: bool,
    calibration_open: bool,
    trial_open: Option<String>,
    trials: u32,
}

impl MarkKeys {
    /// No window open.
    pub fn new() -> Self {
        Self::default()
    }

    /// One key press; `text` is what followed the key on its line (line mode), else "".
    pub fn key(&mut self, key: char, text: &str) -> KeyAction {
        let text = text.trim();
        let toggle = |open: &mut bool, label: &str| {
            *open = !*open;
            KeyAction::Mark(OperatorMark {
                kind: if *open {
                    EventKind::Begin
                } else {
                    EventKind::End
                },
                label: label.to_string(),
                detail: String::new(),
            })
        };
        match key.to_ascii_lowercase() {
            's' => toggle(&mut self.static_open, labels::STATIC_STAND),
            'c' => toggle(&mut self.calibration_open, labels::CALIBRATION_FLEXIONS),
            't' => match self.trial_open.take() {
                Some(label) => KeyAction::Mark(OperatorMark {
                    kind: EventKind::End,
                    label,
                    detail: String::new(),
                }),
                None => {
                    self.trials += 1;
                    let name = if text.is_empty() {
                        format!("trial_{}", self.trials)
                    } else {
                        text.to_string()
                    };
                    let label = format!("{}{name}", labels::TRIAL_PREFIX);
                    self.trial_open = Some(label.clone());
                    KeyAction::Mark(OperatorMark {
                        kind: EventKind::Begin,
                        label,
                        detail: String::new(),
                    })
                }
            },
            'm' => KeyAction::Mark(OperatorMark {
                kind: EventKind::Mark,
                label: MARK_LABEL.to_string(),
                detail: text.to_string(),
            }),
            '?' | 'h' => KeyAction::Help,
            _ => KeyAction::Unknown(key),
        }
    }

    /// One line of standard input (line mode): its first character is the key, the rest
    /// its text; `None` for a blank line.
    pub fn line(&mut self, line: &str) -> Option<KeyAction> {
        let line = line.trim();
        let key = line.chars().next()?;
        Some(self.key(key, &line[key.len_utf8()..]))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn mark(a: Option<KeyAction>) -> OperatorMark {
        match a {
            Some(KeyAction::Mark(m)) => m,
            other => panic!("not a mark: {other:?}"),
        }
    }

    #[test]
    fn window_keys_alternate_begin_and_end() {
        let mut k = MarkKeys::new();
        let got: Vec<String> = [
            "s",
            "s",
            "c",
            "C",
            "t walking_1",
            "t",
            "t",
            "t",
            "m heel strike",
        ]
        .iter()
        .map(|l| mark(k.line(l)).describe())
        .collect();
        assert_eq!(
            got,
            [
                "BEGIN static_stand",
                "END static_stand",
                "BEGIN calibration_flexions",
                "END calibration_flexions",
                "BEGIN trial:walking_1",
                "END trial:walking_1",
                "BEGIN trial:trial_2",
                "END trial:trial_2",
                "MARK mark (heel strike)",
            ]
        );
        assert_eq!(k.line("   "), None);
        assert_eq!(k.line("?"), Some(KeyAction::Help));
        assert_eq!(k.line("x"), Some(KeyAction::Unknown('x')));
        assert_eq!(k.line("é"), Some(KeyAction::Unknown('é')));
    }
}
