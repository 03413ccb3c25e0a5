package main

import (
	"os"
	"path/filepath"
	"reflect"
	"strings"
	"testing"
)

func TestToYAMLLayoutAndQuoting(t *testing.T) {
	v := map[string]interface{}{
		"b": []interface{}{
			map[string]interface{}{"name": "grpc", "port": 50051.0},
			"plain",
			[]interface{}{"x"},
		},
		"a": map[string]interface{}{
			"on": "on", "num": "0.5", "path": "/models/oracle", "empty": map[string]interface{}{},
			"list": []interface{}{}, "f": 0.05, "big": 1e21, "nil": nil, "t": true,
			"colon": "a: b", "multi": "x\ny",
		},
	}
	got, err := toYAML(v)
	if err != nil {
		t.Fatal(err)
	}
	want := strings.Join([]string{
		"a:",
		"  big: 1.0e+21",
		"  colon: \"a: b\"",
		"  empty: {}",
		"  f: 0.05",
		"  list: []",
		"  multi: \"x\\ny\"",
		"  nil: null",
		"  num: \"0.5\"",
		"  \"on\": \"on\"",
		"  path: /models/oracle",
		"  t: true",
		"b:",
		"- name: grpc",
		"  port: 50051",
		"- plain",
		"- - x",
	}, "\n")
	if got != want {
		t.Fatalf("toYaml:\n%s\nwant:\n%s", got, want)
	}
}

func TestToYAMLRefusesNonFinite(t *testing.T) {
	if _, err := toYAML(map[string]interface{}{"x": []interface{}{nan()}}); err == nil {
		t.Fatal("NaN must not render")
	}
}

func nan() float64 {
	zero := 0.0
	return zero / zero
}

func TestSprigSubset(t *testing.T) {
	if got := quote("a\"b", nil, 2.0); got != `"a\"b" "2"` {
		t.Errorf("quote: %s", got)
	}
	if got := defaultValue("d", ""); got != "d" {
		t.Errorf("default of empty string: %v", got)
	}
	if got := defaultValue("d", 0.0); got != "d" {
		t.Errorf("default of zero: %v", got)
	}
	if got := defaultValue("d", false); got != "d" {
		t.Errorf("default of false: %v", got)
	}
	if got := defaultValue("d", "v"); got != "v" {
		t.Errorf("default of set value: %v", got)
	}
	if got := defaultValue("d"); got != "d" {
		t.Errorf("default without value: %v", got)
	}
	if got := indent(2, "a\nb"); got != "  a\n  b" {
		t.Errorf("indent: %q", got)
	}
	if got := nindent(4, "a"); got != "\n    a" {
		t.Errorf("nindent: %q", got)
	}
	if _, err := required("need x", nil); err == nil || err.Error() != "need x" {
		t.Errorf("required nil: %v", err)
	}
	if _, err := required("need x", ""); err == nil {
		t.Error("required empty string must fail")
	}
	if v, err := required("need x", 0.0); err != nil || v != 0.0 {
		t.Errorf("required zero number is set: %v %v", v, err)
	}
	if got := b64enc("tok1\ntok2\n"); got != "dG9rMQp0b2syCg==" {
		t.Errorf("b64enc: %s", got)
	}
	if got := trunc(3, "abcdef"); got != "abc" {
		t.Errorf("trunc: %s", got)
	}
	if got := trunc(-2, "abcdef"); got != "ef" {
		t.Errorf("trunc negative: %s", got)
	}
	if got := trunc(10, "abc"); got != "abc" {
		t.Errorf("trunc short: %s", got)
	}
	if got := trimSuffix("-", "abp-"); got != "abp" {
		t.Errorf("trimSuffix: %s", got)
	}
}

func TestMergeValuesFollowsHelm(t *testing.T) {
	base := map[string]interface{}{
		"tls":  map[string]interface{}{"enabled": false, "secretName": "s"},
		"keep": 1.0, "drop": "x", "list": []interface{}{"a", "b"},
	}
	over := map[string]interface{}{
		"tls": map[string]interface{}{"enabled": true}, "drop": nil, "list": []interface{}{"c"},
	}
	got := mergeValues(base, over)
	want := map[string]interface{}{
		"tls":  map[string]interface{}{"enabled": true, "secretName": "s"},
		"keep": 1.0, "list": []interface{}{"c"},
	}
	if !reflect.DeepEqual(got, want) {
		t.Fatalf("merge: %#v", got)
	}
	if base["drop"] != "x" {
		t.Fatal("merge must not modify its inputs")
	}
}

func writeChart(t *testing.T, files map[string]string) string {
	t.Helper()
	dir := filepath.Join(t.TempDir(), "demo")
	for name, text := range files {
		p := filepath.Join(dir, name)
		if err := os.MkdirAll(filepath.Dir(p), 0o755); err != nil {
			t.Fatal(err)
		}
		if err := os.WriteFile(p, []byte(text), 0o644); err != nil {
			t.Fatal(err)
		}
	}
	return dir
}

func TestRenderIncludesPartialsSkipsEmptyAndSeparatesNotes(t *testing.T) {
	dir := writeChart(t, map[string]string{
		"templates/_helpers.tpl": `{{- define "demo.name" -}}{{ .Release.Name }}-{{ .Chart.Name }}{{- end -}}`,
		"templates/cm.yaml": "kind: ConfigMap\nmetadata:\n  name: {{ include \"demo.name\" . }}\n" +
			"data:{{ toYaml .Values.data | nindent 2 }}",
		"templates/off.yaml":  `{{- if .Values.enabled }}kind: Never{{ end }}`,
		"templates/NOTES.txt": `Installed {{ include "demo.name" . }} in {{ .Release.Namespace }}.`,
	})
	c, err := LoadChart(dir)
	if err != nil {
		t.Fatal(err)
	}
	out, err := c.Render(
		map[string]interface{}{"enabled": false, "data": map[string]interface{}{"k": "v"}},
		map[string]interface{}{"name": "demo", "version": "0.1.0"},
		Release{Name: "r", Namespace: "ns"},
	)
	if err != nil {
		t.Fatal(err)
	}
	want := "---\n# Source: demo/templates/cm.yaml\nkind: ConfigMap\nmetadata:\n  name: r-demo\ndata:\n  k: v\n"
	if out.Manifests != want {
		t.Fatalf("manifests:\n%q\nwant\n%q", out.Manifests, want)
	}
	if out.Notes != "Installed r-demo in ns." {
		t.Fatalf("notes: %q", out.Notes)
	}
}

func TestRenderIsStrictAboutMissingKeysAndUnknownFunctions(t *testing.T) {
	meta := map[string]interface{}{"name": "demo"}
	missing := writeChart(t, map[string]string{"templates/a.yaml": `x: {{ .Values.tpyo }}`})
	c, err := LoadChart(missing)
	if err != nil {
		t.Fatal(err)
	}
	if _, err := c.Render(map[string]interface{}{}, meta, Release{}); err == nil ||
		!strings.Contains(err.Error(), "tpyo") {
		t.Fatalf("a missing key must fail the render, got %v", err)
	}
	unknown := writeChart(t, map[string]string{"templates/a.yaml": `x: {{ sha256sum "a" }}`})
	c, err = LoadChart(unknown)
	if err != nil {
		t.Fatal(err)
	}
	if _, err := c.Render(map[string]interface{}{}, meta, Release{}); err == nil ||
		!strings.Contains(err.Error(), "sha256sum") {
		t.Fatalf("an unimplemented function must fail the parse, got %v", err)
	}
	req := writeChart(t, map[string]string{
		"templates/a.yaml": `x: {{ required "image.repository is required" .Values.repo }}`,
	})
	c, err = LoadChart(req)
	if err != nil {
		t.Fatal(err)
	}
	if _, err := c.Render(map[string]interface{}{"repo": ""}, meta, Release{}); err == nil ||
		!strings.Contains(err.Error(), "image.repository is required") {
		t.Fatalf("required must fail the render, got %v", err)
	}
}

func TestRunNeedsItsInputs(t *testing.T) {
	var sink strings.Builder
	if err := run([]string{"-chart", "x"}, &sink); err == nil {
		t.Fatal("run without -values must fail")
	}
}
