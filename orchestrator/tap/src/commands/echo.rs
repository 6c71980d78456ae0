//! `tap echo`: a topic's messages, decoded (JSON with `--json`).

use super::*;

impl Tap {
    pub(super) fn echo(
        &self,
        topic: &str,
        count: Option<u64>,
        json: bool,
        field: Option<&str>,
        duration: Option<f64>,
        wait: bool,
    ) -> Result {
        let mut subs = subscribe(&self.probe, &[topic.to_string()], None, wait)?;
        let mut n = 0u64;
        let mut field_err = None;
        self.pump(&mut subs, deadline(duration)?, |ev| {
            let Ev::Msg {
                sub,
                bytes,
                recv_wall,
                ..
            } = ev
            else {
                return Ok(true);
            };
            let to_json = |bytes| {
                sub.codec
                    .to_json(bytes)
                    .map_err(Error::decode("decoding a sample on", topic))
            };
            let line = match (field, json) {
                (Some(path), _) => {
                    let v = to_json(bytes)?;
                    match decode::field(&v, path) {
                        Some(x) if json => format!("{x}\n"),
                        Some(Value::String(s)) => format!("{s}\n"),
                        Some(x) => format!("{x}\n"),
                        None => {
                            field_err = Some(Error::Usage(format!(
                                "'{path}' is not a field of {}; fields: {}",
                                sub.codec.type_name(),
                                decode::field_names(&*sub.codec).join(", ")
                            )));
                            return Ok(false);
                        }
                    }
                }
                (None, true) => format!("{}\n", to_json(bytes)?),
                (None, false) => decode::human(topic, &*sub.codec, bytes, recv_wall),
            };
            if !emit(&line) {
                return Ok(false);
            }
            n += 1;
            Ok(count.is_none_or(|c| n < c))
        })?;
        match field_err {
            Some(e) => Err(e),
            None => Ok(()),
        }
    }
}
