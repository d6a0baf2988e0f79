"""Built-in study files (fgbias.study.studyfile): ``fgbias paper --study NAME``."""
