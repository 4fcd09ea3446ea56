//! Operator marks of `kneelog record udp` (keys in `kneelog_ingest::marks`): at a terminal,
//! single keys without Enter (canonical mode and echo off, so Ctrl-C still stops the
//! recording); otherwise one mark per line of standard input, so scripts and tests can mark.

use std::io::{BufRead, IsTerminal, Read};
use std::sync::mpsc::Sender;

use kneelog_ingest::marks::{KEY_HELP, KeyAction, MarkKeys, OperatorMark};
use nix::sys::termios::{LocalFlags, SetArg, Termios, tcgetattr, tcsetattr};

/// Restores the terminal's settings when dropped: at the end of the recording, after Ctrl-C
/// or SIGTERM (both only set the stop flag, so the command returns normally) and on a panic.
#[derive(Debug)]
pub struct TerminalGuard {
    saved: Option<Termios>,
}

impl Drop for TerminalGuard {
    fn drop(&mut self) {
        if let Some(t) = self.saved.take() {
            let _ = tcsetattr(std::io::stdin(), SetArg::TCSANOW, &t);
        }
    }
}

/// True when standard input is a terminal this process may reconfigure: a background job
/// that changed it would be stopped by SIGTTOU.
fn foreground_terminal() -> bool {
    let stdin = std::io::stdin();
    stdin.is_terminal()
        && nix::unistd::tcgetpgrp(&stdin).is_ok_and(|pg| pg == nix::unistd::getpgrp())
}

/// Puts a foreground terminal in key-at-a-time mode (canonical input and echo off, signals
/// kept); `None` elsewhere.
fn key_mode() -> Option<Termios> {
    if !foreground_terminal() {
        return None;
    }
    let stdin = std::io::stdin();
    let saved = tcgetattr(&stdin).ok()?;
    let mut raw = saved.clone();
    raw.local_flags
        .remove(LocalFlags::ICANON | LocalFlags::ECHO);
    raw.control_chars[nix::sys::termios::SpecialCharacterIndices::VMIN as usize] = 1;
    raw.control_chars[nix::sys::termios::SpecialCharacterIndices::VTIME as usize] = 0;
    tcsetattr(&stdin, SetArg::TCSANOW, &raw).ok()?;
    Some(saved)
}

/// Echoes what a key did on stderr (on its own line, above the status line).
fn echo(a: &KeyAction, tty: bool) {
    let pre = if tty { "\r\x1b[K" } else { "" };
    match a {
        KeyAction::Mark(m) => eprintln!("{pre}kneelog: {}", m.describe()),
        KeyAction::Help => eprintln!("{pre}kneelog: {KEY_HELP}"),
        KeyAction::Unknown(c) => eprintln!("{pre}kneelog: key {c:?} is no mark ({KEY_HELP})"),
    }
}

/// Starts reading marks from standard input into `tx` on a thread of its own (it ends at
/// the end of input or when the recorder is gone). The guard, kept by the caller, puts the
/// terminal back.
pub fn start(tx: Sender<OperatorMark>) -> TerminalGuard {
    let saved = key_mode();
    let keys = saved.is_some();
    if keys {
        eprintln!("kneelog: {KEY_HELP}");
    }
    let tty = std::io::stderr().is_terminal();
    let spawned = std::thread::Builder::new()
        .name("kneelog-marks".into())
        .spawn(move || {
            let mut m = MarkKeys::new();
            let send = |a: KeyAction| {
                echo(&a, tty);
                match a {
                    KeyAction::Mark(mark) => tx.send(mark).is_ok(),
                    _ => true,
                }
            };
            if keys {
                for b in std::io::stdin().lock().bytes() {
                    let Ok(b) = b else { return };
                    // Enter and spaces are not keys; a byte above ASCII is no mark key.
                    if b.is_ascii_whitespace() {
                        continue;
                    }
                    if !send(m.key(char::from(b), "")) {
                        return;
                    }
                }
            } else {
                for line in std::io::stdin().lock().lines() {
                    let Ok(line) = line else { return };
                    if let Some(a) = m.line(&line)
                        && !send(a)
                    {
                        return;
                    }
                }
            }
        });
    if let Err(e) = spawned {
        eprintln!("kneelog: operator marks unavailable ({e})");
    }
    TerminalGuard { saved }
}
